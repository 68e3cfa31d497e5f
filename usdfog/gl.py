"""The one place that creates GL contexts and builds programs from shaders/.

Shader files hold one program each, with stage sections selected by the
defines VERTEX_SHADER / FRAGMENT_SHADER / COMPUTE_SHADER. `#include "x.glsl"`
pulls in shared snippets. Each file gets a `#line` source number, and
compiler messages are mapped back to file names.
"""

from __future__ import annotations

import functools
import importlib.resources
import re

import moderngl

from .errors import RenderError

GLSL_VERSION = "#version 430 core"
_INCLUDE = re.compile(r'^\s*#include\s+"([^"]+)"\s*$')


@functools.cache
def shader_dir():
    return importlib.resources.files("usdfog.shaders")


def create_context() -> moderngl.Context:
    """A headless OpenGL 4.3+ context through EGL (Mesa's llvmpipe without a GPU)."""
    try:
        return moderngl.create_standalone_context(backend="egl", require=430)
    except Exception as exc:  # moderngl raises bare Exceptions from the EGL loader
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise RenderError(
            f"cannot create a headless OpenGL 4.3 context through EGL ({first}); "
            "install Mesa's EGL (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1)") from None


@functools.cache
def default_context() -> moderngl.Context:
    """The process's shared context: creating one through EGL costs about half a second."""
    return create_context()


def _expand(name: str, files: list[str]) -> str:
    index = len(files)
    files.append(name)
    out = [f"#line 1 {index}"]
    text = (shader_dir() / name).read_text()
    for number, line in enumerate(text.splitlines(), start=1):
        match = _INCLUDE.match(line)
        if match:
            out.append(_expand(match.group(1), files))
            out.append(f"#line {number + 1} {index}")
        else:
            out.append(line)
    return "\n".join(out)


def source(name: str, stage: str, defines: dict[str, object] | None = None) -> tuple[str, list[str]]:
    """GLSL for one stage of shaders/`name`, and the file list its #line numbers index."""
    files: list[str] = []
    body = _expand(name, files)
    header = [GLSL_VERSION, f"#define {stage}_SHADER 1"]
    header += [f"#define {key} {value}" for key, value in (defines or {}).items()]
    return "\n".join(header) + "\n" + body, files


def _compile_error(exc: Exception, name: str, files: list[str]) -> RenderError:
    text = " ".join(str(exc).split())
    # Mesa reports "<source>:<line>(<col>)"; name the file instead of the number.
    text = re.sub(r"\b(\d+):(\d+)\((\d+)\)",
                  lambda m: f"{files[int(m.group(1))] if int(m.group(1)) < len(files) else '?'}:{m.group(2)}",
                  text)
    return RenderError(f"shaders/{name}: {text}")


def program(ctx: moderngl.Context, name: str, defines: dict[str, object] | None = None) -> moderngl.Program:
    vertex, files = source(name, "VERTEX", defines)
    fragment, _ = source(name, "FRAGMENT", defines)
    try:
        return ctx.program(vertex_shader=vertex, fragment_shader=fragment)
    except Exception as exc:
        raise _compile_error(exc, name, files) from None


def compute(ctx: moderngl.Context, name: str, defines: dict[str, object] | None = None) -> moderngl.ComputeShader:
    text, files = source(name, "COMPUTE", defines)
    try:
        return ctx.compute_shader(text)
    except Exception as exc:
        raise _compile_error(exc, name, files) from None
