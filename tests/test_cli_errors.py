"""The CLI's error contract, run for real on .usda files (no mocks).

Bad input gets: a one-line `usdfog: error: <message>` on stderr naming the file, prim or attribute
at fault; the documented exit code (usdfog/errors.py); no traceback; no output file and no stray
temporary file next to it; and the input stage left byte-identical.

stderr is captured at the file-descriptor level (capfd, not capsys) so that diagnostics pxr's C++
side writes straight to fd 2 count against the "exactly one line" rule too.
"""

from __future__ import annotations

import json
import os
import pwd
import shutil
import string
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from usdfog.cli import main
from usdfog.errors import InputError, OutputError, SceneError

FAST = ["--resolution", "32x24", "--steps", "8"]
USAGE = 2

# -- the valid base stage and its variants ---------------------------------------------------------

BASE_STAGE = string.Template('''#usda 1.0
(
    defaultPrim = "World"
    metersPerUnit = 1
    upAxis = "Y"
)

def Xform "World"
{
$cameras
$lights
    def Cube "Ground"
    {
        double size = 1
        float3 xformOp:scale = (10, 0.1, 10)
        uniform token[] xformOpOrder = ["xformOp:scale"]
    }
$fog
}
''')

CAMERA = '''
    def Camera "$name"
    {
        float focalLength = 35
        float horizontalAperture = 36
        float verticalAperture = 24
        float2 clippingRange = (0.1, 100)
        double3 xformOp:translate = (0, 1.5, 6)
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }
'''

SPHERE_LIGHT = '''
    def SphereLight "Lamp"
    {
        float inputs:intensity = 300
        float inputs:radius = 0.05
        bool inputs:normalize = 1
        double3 xformOp:translate = (0, 2, 0)
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }
'''

TEXTURED_DOME = '''
    def DomeLight "Sky"
    {
        float inputs:intensity = 3
        asset inputs:texture:file = @sky.exr@
    }
'''

FOG_PROPERTIES = {
    "extinction": "float usdfog:extinction = 0.2",
    "albedo": "float usdfog:albedo = 0.9",
    "ambient": "float usdfog:ambient = 0.01",
    "extent": "float3[] extent = [(-5, 0, -5), (5, 4, 5)]",
}


def camera(name: str = "Camera") -> str:
    return string.Template(CAMERA).substitute(name=name)


def fog(**override: str | None) -> str:
    """The /World/Fog Volume; `name=None` drops a property, `name="..."` replaces its line."""
    props = {**FOG_PROPERTIES, **override}
    body = "\n".join(f"        {line}" for line in props.values() if line is not None)
    return f'''
    def Volume "Fog" (
        prepend apiSchemas = ["FogMediumAPI"]
    )
    {{
{body}
    }}
'''


def stage_text(*, cameras: str | None = None, lights: str = SPHERE_LIGHT, fog_block: str | None = None) -> str:
    return BASE_STAGE.substitute(cameras=camera() if cameras is None else cameras, lights=lights,
                                 fog=fog() if fog_block is None else fog_block)


# -- helpers ---------------------------------------------------------------------------------------


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def listing(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir()) if directory.is_dir() else []


def run(capfd, *args) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    out, err = capfd.readouterr()
    return code, out, err


def assert_one_line_error(code: int, out: str, err: str, expected_code: int, *names: str):
    assert code == expected_code, f"exit {code}, expected {expected_code}; stderr: {err!r}"
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"stderr is not one line: {err!r}"
    assert lines[0].startswith("usdfog: error: "), lines[0]
    for name in names:
        assert name in lines[0], f"{name!r} not named in {lines[0]!r}"
    assert out == "", f"unexpected stdout: {out!r}"


class Untouched:
    """Snapshots the stage's bytes and the output directory's listing; `check()` asserts that the
    failed command changed neither and wrote no output file."""

    def __init__(self, stage: Path, output: Path | None, volatile: bool = False):
        # volatile: a directory whose entries others change (/proc lists every process): only entries
        # named after the output (the file itself, temporary siblings) are compared.
        self.stage, self.output, self.volatile = stage, output, volatile
        self.stage_bytes = stage.read_bytes() if stage.is_file() else None
        self.stage_kind = "file" if stage.is_file() else "dir" if stage.is_dir() else "missing"
        self.out_dir = output.parent if output is not None else None
        self.out_listing = listing(self.out_dir) if self.out_dir is not None else None
        self.out_existed_as_dir = output is not None and output.is_dir()
        self.out_dir_listing = listing(output) if self.out_existed_as_dir else None

    def check(self):
        if self.stage_kind == "file":
            assert self.stage.read_bytes() == self.stage_bytes, f"{self.stage} was modified"
        elif self.stage_kind == "dir":
            assert self.stage.is_dir()
        else:
            assert not self.stage.exists()
        if self.output is None:
            return
        if self.out_existed_as_dir:
            assert self.output.is_dir() and listing(self.output) == self.out_dir_listing
        else:
            assert not self.output.exists(), f"{self.output} was written"
        now, before = listing(self.out_dir), self.out_listing
        if self.volatile:
            now, before = ([n for n in names if self.output.stem in n] for names in (now, before))
        assert now == before, f"stray files in {self.out_dir}: {set(now) - set(before)}"


def render_refused(capfd, stage: Path, output: Path, code: int, *names: str, args=(), volatile: bool = False):
    """`usdfog render STAGE ARGS -o OUTPUT` fails with exit `code` and one error line naming `names`,
    and leaves the stage and the output's directory as they were (Untouched)."""
    guard = Untouched(stage, output, volatile)
    assert_one_line_error(*run(capfd, "render", stage, *args, "-o", output, *FAST), code, *names)
    guard.check()


@pytest.fixture
def base(tmp_path) -> Path:
    return write(tmp_path / "shot.usda", stage_text())


@pytest.fixture
def out(tmp_path) -> Path:
    return tmp_path / "out.png"


# -- as another user (chmod does not stop root) ----------------------------------------------------


def _unprivileged_prefix() -> list[str]:
    """Argv prefix that drops to `nobody` when running as root; nothing when already unprivileged."""
    if os.geteuid() != 0:
        return []
    nobody = pwd.getpwnam("nobody")
    if shutil.which("setpriv"):
        return ["setpriv", f"--reuid={nobody.pw_uid}", f"--regid={nobody.pw_gid}", "--clear-groups"]
    # Both come with util-linux, which Debian marks required.
    return ["runuser", "-u", "nobody", "--"]


def run_unprivileged(*args, cwd: Path) -> tuple[int, str, str]:
    argv = _unprivileged_prefix() + [sys.executable, "-c",
                                     "import sys; from usdfog.cli import main; sys.exit(main(sys.argv[1:]))",
                                     *map(str, args)]
    env = {k: v for k, v in os.environ.items() if k != "USDFOG_DEBUG"}
    proc = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=120)
    return proc.returncode, proc.stdout, proc.stderr


def directory_for_nobody(prefix: str, mode: int):
    """For a fixture to yield from: a temporary directory of `mode`, so that `nobody` can use it
    (pytest's tmp_path is 0700); afterwards what the test left in it made removable, and removed."""
    directory = Path(tempfile.mkdtemp(prefix=prefix))
    directory.chmod(mode)
    yield directory
    for path in directory.rglob("*"):
        if not path.is_symlink():
            path.chmod(0o755 if path.is_dir() else 0o644)
    shutil.rmtree(directory)


@pytest.fixture
def shared_dir():
    """A temporary directory `nobody` can traverse and read."""
    yield from directory_for_nobody("usdfog-cli-errors-", 0o755)


# -- the stage file --------------------------------------------------------------------------------


def test_missing_stage(capfd, tmp_path, out):
    stage = tmp_path / "nope.usda"
    render_refused(capfd, stage, out, InputError.exit_code, "nope.usda")


def test_stage_is_a_directory(capfd, tmp_path, out):
    stage = tmp_path / "shot.usda"
    stage.mkdir()
    render_refused(capfd, stage, out, InputError.exit_code, str(stage))


@pytest.mark.parametrize("which", ["stage", "layer"])
def test_unreadable_input(shared_dir, which):
    """chmod 000, read by `nobody` (root reads whatever the mode bits say)."""
    stage = write(shared_dir / "shot.usda", stage_text())
    secret = write(shared_dir / "secret.usda", stage_text() if which == "stage" else "#usda 1.0\n")
    secret.chmod(0o000)
    args = [secret] if which == "stage" else [stage, "--layer", secret]
    out = shared_dir / "out.png"
    shared_dir.chmod(0o777)  # writable, so only the unreadable file can be at fault
    try:
        guard, secret_guard = Untouched(stage, out), Untouched(secret, None)
        result = run_unprivileged("render", *args, "-o", out, *FAST, cwd=shared_dir)
        assert_one_line_error(*result, InputError.exit_code, "secret.usda")
        guard.check()
        secret_guard.check()
    finally:
        shared_dir.chmod(0o755)


@pytest.mark.parametrize("name, text, expected", [
    ("x.usda", "this is a text file, not a USD layer\n", "x.usda"),
    ("x.usda", '#usda 1.0\ndef Xform "World" {\n    float broken = \n', "x.usda"),
    ("x.txt", stage_text(), "x.txt"),
], ids=["text-named-usda", "truncated-usda", "unknown-extension"])
def test_not_a_usd_file(capfd, tmp_path, out, name, text, expected):
    stage = write(tmp_path / name, text)
    render_refused(capfd, stage, out, InputError.exit_code, expected)


def test_missing_layer(capfd, base, tmp_path, out):
    layer = tmp_path / "grade_override.usda"
    render_refused(capfd, base, out, InputError.exit_code, "grade_override.usda", args=["--layer", layer])


# -- camera ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("cameras, args, names", [
    ("", [], ["shot.usda", "no camera"]),
    (camera("Camera") + camera("Witness"), [], ["/World/Camera", "/World/Witness", "--camera"]),
    (None, ["--camera", "/World/Nope"], ["/World/Nope"]),
    (None, ["--camera", "/World"], ["/World", "Camera"]),
    (None, ["--camera", "/World/Ground"], ["/World/Ground", "Camera"]),
], ids=["no-camera", "two-cameras", "missing-prim", "xform-not-camera", "cube-not-camera"])
def test_camera_errors(capfd, tmp_path, out, cameras, args, names):
    stage = write(tmp_path / "shot.usda", stage_text(cameras=cameras))
    render_refused(capfd, stage, out, SceneError.exit_code, *names, args=args)


# -- the fog medium --------------------------------------------------------------------------------


@pytest.mark.parametrize("override, attribute", [
    ({"extinction": "float usdfog:extinction = -0.2"}, "usdfog:extinction"),
    ({"albedo": "float usdfog:albedo = 1.5"}, "usdfog:albedo"),
    ({"albedo": "float usdfog:albedo = -0.1"}, "usdfog:albedo"),
    ({"ambient": "float usdfog:ambient = -1"}, "usdfog:ambient"),
    ({"extinction": "float usdfog:extinction = nan"}, "usdfog:extinction"),
    ({"extinction": "float usdfog:extinction = inf"}, "usdfog:extinction"),
    ({"extinction": "double usdfog:extinction = 0.5"}, "usdfog:extinction"),
    ({"extinction": "float usdfog:extintion = 0.5"}, "usdfog:extintion"),
    ({"extent": None}, "extent"),
    ({"extent": "float3[] extent = [(5, 0, -5), (-5, 4, 5)]"}, "extent"),
], ids=["negative-extinction", "albedo-1.5", "albedo-negative", "negative-ambient", "nan-extinction",
        "inf-extinction", "double-extinction", "misspelt-extinction", "no-extent", "inverted-extent"])
def test_fog_medium_errors(capfd, tmp_path, out, override, attribute):
    stage = write(tmp_path / "shot.usda", stage_text(fog_block=fog(**override)))
    render_refused(capfd, stage, out, SceneError.exit_code, "/World/Fog", attribute)


def test_fog_medium_errors_in_inspect_too(capfd, tmp_path):
    stage = write(tmp_path / "shot.usda", stage_text(fog_block=fog(albedo="float usdfog:albedo = 1.5")))
    guard = Untouched(stage, None)
    assert_one_line_error(*run(capfd, "inspect", stage), SceneError.exit_code, "/World/Fog", "usdfog:albedo")
    guard.check()


# -- lights ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("lights", ["", TEXTURED_DOME], ids=["no-light", "only-textured-dome"])
def test_no_supported_light(capfd, tmp_path, out, lights):
    stage = write(tmp_path / "shot.usda", stage_text(lights=lights))
    render_refused(capfd, stage, out, SceneError.exit_code, "shot.usda", "no supported light")


# -- the output ------------------------------------------------------------------------------------


def test_unknown_output_format(capfd, base, tmp_path):
    output = tmp_path / "out.bmp"
    render_refused(capfd, base, output, OutputError.exit_code, "out.bmp")


def test_output_is_a_directory(capfd, base, tmp_path):
    output = tmp_path / "render.png"
    output.mkdir()
    render_refused(capfd, base, output, OutputError.exit_code, "render.png")


def test_output_in_missing_directory(capfd, base, tmp_path):
    output = tmp_path / "renders" / "out.png"
    render_refused(capfd, base, output, OutputError.exit_code, str(output))
    assert not output.parent.exists()


def test_output_in_read_only_directory(shared_dir):
    """A 0555 directory, written to by `nobody` (root's writes ignore the mode bits)."""
    stage = write(shared_dir / "shot.usda", stage_text())
    renders = shared_dir / "renders"
    renders.mkdir()
    renders.chmod(0o555)
    output = renders / "out.png"
    guard = Untouched(stage, output)
    result = run_unprivileged("render", stage, "-o", output, *FAST, cwd=shared_dir)
    assert_one_line_error(*result, OutputError.exit_code, str(output))
    guard.check()


@pytest.mark.parametrize("output", ["/proc/usdfog-out.png", "/sys/usdfog-out.png"])
def test_output_on_unwritable_filesystem(capfd, base, output):
    """/proc and /sys refuse new files even to root, whatever os.access says."""
    output = Path(output)
    render_refused(capfd, base, output, OutputError.exit_code, str(output), volatile=True)


# -- usage errors (typer's) ------------------------------------------------------------------------


@pytest.mark.parametrize("resolution", ["3y", "x24", "32x24x2", "0x24"])
def test_malformed_resolution(capfd, base, out, resolution):
    guard = Untouched(base, out)
    code, _, err = run(capfd, "render", base, "-o", out, "--resolution", resolution, "--steps", "8")
    assert code == USAGE, err
    assert "Traceback" not in err
    guard.check()


# -- what does work --------------------------------------------------------------------------------


def test_stage_without_fog_renders_with_a_note(capfd, tmp_path, out):
    stage = write(tmp_path / "shot.usda", stage_text(fog_block=""))
    before = stage.read_bytes()
    code, stdout, err = run(capfd, "render", stage, "-o", out, *FAST)
    assert code == 0, err
    assert "Traceback" not in err and "error" not in err
    assert "without fog" in err
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert stage.read_bytes() == before
    assert listing(tmp_path) == ["out.png", "shot.usda"]  # no temporary file left behind

    import OpenImageIO as oiio
    image = oiio.ImageInput.open(str(out))
    try:
        spec = image.spec()
        assert (spec.width, spec.height, spec.nchannels) == (32, 24, 3)
    finally:
        image.close()


def test_inspect_text(capfd, base):
    before = base.read_bytes()
    code, stdout, err = run(capfd, "inspect", base)
    assert code == 0, err
    assert "Traceback" not in err
    for path in ("/World/Camera", "/World/Lamp", "/World/Fog"):
        assert path in stdout
    assert base.read_bytes() == before


def test_inspect_json(capfd, base):
    before = base.read_bytes()
    code, stdout, err = run(capfd, "inspect", "--json", base)
    assert code == 0, err
    report = json.loads(stdout)
    assert report["camera"]["path"] == "/World/Camera"
    assert report["lights"][0]["path"] == "/World/Lamp"
    assert len(report["lights"]) == 1
    assert report["medium"]["path"] == "/World/Fog"
    assert base.read_bytes() == before
