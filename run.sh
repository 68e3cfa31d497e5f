#!/usr/bin/env bash
# usdfog's two entry points for a fresh Debian machine with Python 3.11+:
#   ./run.sh example [FIT-OPTIONS...]      set up, then fit the bundled street-lamps example to its
#                                          target and render the result
#   ./run.sh test [PYTEST-ARGS...]         set up, then run the test suite
# Set-up is idempotent and quiet when there is nothing to do: it installs Mesa's
# headless EGL through apt-get when missing, and keeps a virtual environment in
# .venv that is re-installed only when pyproject.toml changes.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cd "$ROOT"
VENV="$ROOT/.venv"
BLENDER_VENV="$ROOT/.venv-blender"
STAMP="$VENV/.usdfog-install-stamp"
MESA_PACKAGES="libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1"
# What bpy (Blender as a module, for tests/test_blender.py and usdfog blender) links to, by soname and
# the Debian package that has it.
BPY_LIBS="libX11.so.6:libx11-6 libXrender.so.1:libxrender1 libXfixes.so.3:libxfixes3 libXi.so.6:libxi6
          libxkbcommon.so.0:libxkbcommon0 libSM.so.6:libsm6 libXext.so.6:libxext6 libGL.so.1:libgl1"
EXAMPLE_DIR="examples/street_lamps"
EXAMPLE="$EXAMPLE_DIR/street_lamps.usda"
OUT="out/street_lamps"

say() { echo "run.sh: $*" >&2; }
die() { say "$*"; exit 1; }

usage() {
    cat >&2 <<EOF
usage: ./run.sh example [fit options...]      set up, fit $EXAMPLE to its target, write $OUT/
       ./run.sh test [pytest args...]         set up, then run the test suite (python -m pytest -q)
EOF
    exit 2
}

# --- system packages --------------------------------------------------------------------------

# apt_install PKG...: install Debian packages as root, or through passwordless sudo.
apt_install() {
    local runner=()
    if [ "$(id -u)" -ne 0 ]; then
        if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
            runner=(sudo -n)
        else
            die "missing system packages and no root or passwordless sudo; install them with: apt-get install $*"
        fi
    fi
    command -v apt-get >/dev/null 2>&1 || die "missing system packages and no apt-get; install: $*"
    say "installing $* (apt-get)"
    local log
    log="$(mktemp)"
    if ! { "${runner[@]}" env DEBIAN_FRONTEND=noninteractive apt-get update -qq &&
           "${runner[@]}" env DEBIAN_FRONTEND=noninteractive \
               apt-get install -y -qq --no-install-recommends "$@"; } </dev/null >"$log" 2>&1; then
        tail -n 20 "$log" >&2
        rm -f "$log"
        die "apt-get could not install: $*"
    fi
    rm -f "$log"
}

ldconfig_cache() {
    local ldconfig
    ldconfig="$(command -v ldconfig || true)"
    [ -n "$ldconfig" ] || for ldconfig in /sbin/ldconfig /usr/sbin/ldconfig; do [ -x "$ldconfig" ] && break; done
    "$ldconfig" -p 2>/dev/null || true
}

mesa_missing() {
    local cache lib found
    cache="$(ldconfig_cache)"
    for lib in libEGL.so.1 libEGL_mesa.so.0 libgbm.so.1; do
        grep -q "^[[:space:]]*${lib//./\\.} " <<<"$cache" || { echo "$lib"; return 0; }
    done
    # Mesa's software rasteriser (llvmpipe), from libgl1-mesa-dri: classic DRI drivers,
    # or the single gallium library of Mesa 24.2 and later.
    found=no
    for lib in /usr/lib/*/dri/swrast_dri.so /usr/lib/*/dri/kms_swrast_dri.so /usr/lib/dri/swrast_dri.so \
               /usr/lib/*/dri/libgallium_dri.so /usr/lib/*/libgallium-*.so /usr/lib64/dri/swrast_dri.so; do
        [ -e "$lib" ] && { found=yes; break; }
    done
    [ "$found" = yes ] || { echo "swrast_dri.so"; return 0; }
    return 1
}

ensure_mesa() {
    local missing
    missing="$(mesa_missing)" || return 0
    say "Mesa's headless EGL is not installed ($missing missing)"
    apt_install $MESA_PACKAGES
    missing="$(mesa_missing)" && die "still missing $missing after installing $MESA_PACKAGES"
    return 0
}

# bpy's shared libraries (X11 client libraries and libGL; it opens no display): the packages of
# those missing.
bpy_missing() {
    local cache entry packages=()
    cache="$(ldconfig_cache)"
    for entry in $BPY_LIBS; do
        grep -q "^[[:space:]]*${entry%%:*}" <<<"$cache" || packages+=("${entry#*:}")
    done
    echo "${packages[*]}"
}

# Blender as a Python module for tests/test_blender.py, in an environment of its own: bpy 5.0 has
# wheels for Python 3.11 alone and pins numpy < 2, which .venv does not take. usdfog runs bpy in a
# child process, with the interpreter $USDFOG_BLENDER_PYTHON names.
ensure_blender_venv() {
    local py log want
    py=""
    for cand in python3.11 python3; do
        if command -v "$cand" >/dev/null 2>&1 &&
           "$cand" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' 2>/dev/null; then
            py="$(command -v "$cand")"
            break
        fi
    done
    [ -n "$py" ] || die "the Blender tests need Python 3.11 (bpy 5.0 has wheels for it alone); install python3.11"
    if [ ! -x "$BLENDER_VENV/bin/python" ] || ! "$BLENDER_VENV/bin/python" -c 'import sys' >/dev/null 2>&1; then
        rm -rf "$BLENDER_VENV"
        "$py" -m venv "$BLENDER_VENV" || die "could not create $BLENDER_VENV with $py"
    fi
    want="$(sha256sum pyproject.toml | cut -d' ' -f1)"
    if ! [ -f "$BLENDER_VENV/.usdfog-install-stamp" ] || [ "$(cat "$BLENDER_VENV/.usdfog-install-stamp")" != "$want" ]; then
        say "installing bpy (Blender as a module) into .venv-blender"
        log="$(mktemp)"
        if ! { "$BLENDER_VENV/bin/python" -m pip install -q --disable-pip-version-check "bpy>=5.0,<5.1" &&
               "$BLENDER_VENV/bin/python" -m pip install -q --disable-pip-version-check --no-deps -e .; } </dev/null >"$log" 2>&1; then
            filter_pip "$log"
            rm -f "$log"
            die "pip could not install bpy into .venv-blender"
        fi
        filter_pip "$log"
        rm -f "$log"
        echo "$want" >"$BLENDER_VENV/.usdfog-install-stamp"
    fi
    export USDFOG_BLENDER_PYTHON="$BLENDER_VENV/bin/python"
}

ensure_bpy_libs() {
    local missing
    missing="$(bpy_missing)"
    [ -n "$missing" ] || return 0
    say "the libraries Blender's bpy links to are not installed ($missing)"
    # shellcheck disable=SC2086 # one word per package
    apt_install $missing
    missing="$(bpy_missing)"
    [ -z "$missing" ] || die "still missing $missing after installing them"
}

# --- Python environment -------------------------------------------------------------------------

find_python() {
    local cand
    if [ -n "${PYTHON:-}" ]; then
        set -- "$PYTHON"
    else
        set -- python3 python3.14 python3.13 python3.12 python3.11
    fi
    for cand in "$@"; do
        command -v "$cand" >/dev/null 2>&1 || continue
        if "$cand" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' 2>/dev/null; then
            echo "$cand"
            return 0
        fi
    done
    return 1
}

# pip's "Location ... is ignored" lines (missing local indexes of this machine's pip config) are noise.
filter_pip() { grep -Ev "^WARNING: (Location|Url) .* is ignored" "$1" >&2 || true; }

# ensure_venv [EXTRA]: .venv with usdfog installed editable, with the extra EXTRA ("test": pytest,
# Playwright, bpy's wheel, 1.2 GB in all) or without one (what `./run.sh example` needs).
ensure_venv() {
    local extra="${1:-}" spec=. py version log base want have
    [ -z "$extra" ] || spec=".[$extra]"
    if [ -x "$VENV/bin/python" ] && ! "$VENV/bin/python" -c 'import sys' >/dev/null 2>&1; then
        say "$VENV is broken (its Python is gone); re-creating it"
        rm -rf "$VENV"
    fi
    if [ ! -x "$VENV/bin/python" ]; then
        py="$(find_python)" || die "no Python 3.11 or newer found (looked for python3, python3.11..3.14); install python3 (>= 3.11) or set PYTHON"
        version="$("$py" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
        if ! "$py" -c 'import ensurepip, venv' >/dev/null 2>&1; then
            # Debian splits venv/ensurepip off into python3.X-venv.
            apt_install "python${version}-venv"
        fi
        say "creating $VENV with $py (Python $version)"
        rm -rf "$VENV"
        "$py" -m venv "$VENV" || die "could not create $VENV with $py"
    fi
    base="$(sha256sum pyproject.toml | cut -d' ' -f1) $("$VENV/bin/python" -c 'import sys; print(sys.version)' | head -n1)"
    want="$base [$extra]"
    if [ -f "$STAMP" ]; then
        have="$(cat "$STAMP")"
        # The test extra has everything the plain install has (a stamp without brackets: an older
        # run.sh's, which always installed it).
        if [ "$have" = "$want" ] || [ "$have" = "$base [test]" ] || [ "$have" = "$base" ]; then
            return 0
        fi
    fi
    say "installing usdfog and its dependencies into .venv (pip install -e '$spec')"
    log="$(mktemp)"
    rm -f "$STAMP"
    if ! "$VENV/bin/python" -m pip install -q --disable-pip-version-check -e "$spec" </dev/null >"$log" 2>&1; then
        filter_pip "$log"
        rm -f "$log"
        die "pip install -e '$spec' failed"
    fi
    filter_pip "$log"
    rm -f "$log"
    echo "$want" >"$STAMP"
}

# Debian's chromium: the browser tests/test_draw.py drives (through Playwright; browser downloads
# of Playwright's own are not used).
ensure_chromium() {
    [ -x /usr/bin/chromium ] && return 0
    say "Debian's chromium is not installed (the draw page's browser tests need it)"
    apt_install chromium
    [ -x /usr/bin/chromium ] || die "still no /usr/bin/chromium after installing chromium"
}

setup() {   # setup [EXTRA]
    ensure_mesa
    ensure_venv "${1:-}"
}

# --- commands -----------------------------------------------------------------------------------

[ $# -ge 1 ] || usage
command="$1"
shift
case "$command" in
    example)
        setup
        mkdir -p "$OUT"
        # The fit: patterns and target come from the example's fit.usda; the stage is not touched.
        "$VENV/bin/usdfog" fit "$EXAMPLE" --layer "$EXAMPLE_DIR/fit.usda" \
            --out "$OUT/street_lamps.fogfit.usda" --report "$OUT/report" "$@"
        # The fitted shot: the stage with the override layer over it.
        "$VENV/bin/usdfog" render "$EXAMPLE" --layer "$OUT/street_lamps.fogfit.usda" -o "$OUT/fitted.png"
        echo "wrote $ROOT/$OUT/: street_lamps.fogfit.usda (the override layer), fitted.png, report/"
        ;;
    test)
        setup test
        ensure_chromium
        ensure_bpy_libs
        ensure_blender_venv
        # Two worker processes, each running whole modules (a module's fixtures, such as
        # test_batch's Dask cluster, are made once, in one process): the suite keeps about 1.15
        # cores busy in one process, so on the 2-core CI machine two processes fill both.
        # USDFOG_TEST_WORKERS=0 runs it in this process; a later -n on the command line wins.
        exec "$VENV/bin/python" -m pytest -q -n "${USDFOG_TEST_WORKERS:-2}" --dist loadfile "$@"
        ;;
    -h|--help|help)
        usage
        ;;
    *)
        say "unknown command: $command"
        usage
        ;;
esac
