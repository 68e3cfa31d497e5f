"""The set-up rules: what makes a control pattern and the fit's weights valid, in one place.

Every front-end asks these functions and passes their message on, so that a refusal reads the same
wherever it comes from:
- `usdfog pattern add` and `pattern settings`, through usd/write.py (`add_patterns`, `configure`),
- the draw page (draw/session.py: `Session.check` and `_configured`, its HTTP 400 carries the line),
- the stage reader (usd/read.py: what a stage holds, checked as far as the stage alone tells),
- the fit (fit/problem.py: a ray's light, which needs the rendered scene and the image sizes).

`check_pattern` is the whole rule; its parts (`check_shape`, `check_name`, `check_light`,
`check_inside`) are what the reader and the fit apply where they know only part of the context
(the reader has no image sizes, the fit no other patterns to name against).

Messages name what is at fault as the front-end knows it: the command line's options (`OPTIONS`:
`--scene`, `--light`; the page uses these too, its fields are the options) or the stage's attributes
(`attributes(prim)`: `/UsdFogFit/fog1.usdfog:pattern:light`). A refusal is a UsageError where the
request itself is malformed (points without a length, outside their image, too many samples) and a
SceneError where it disagrees with the stage (a name taken, a light that is not one); the page
answers both as its 400, the reader as a SceneError.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Callable, Mapping

from . import limits
from .errors import SceneError, UsageError
from .patterns import KINDS

SETTINGS_PATH = "/UsdFogFit"     # the FogFitSettings prim (usd/read.py and usd/write.py use this one)
NO_LENGTH = "the two points coincide (a pattern needs a length)"
BAD_NAME = "not a valid prim name (letters, digits, _; not starting with a digit)"
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def valid_name(name) -> bool:
    """Whether `name` can be a pattern's prim name: the whole string (a trailing newline is not
    part of a name) of letters, digits and _, not starting with a digit (check_name; `pattern
    remove` asks it too)."""
    return isinstance(name, str) and _NAME.fullmatch(name) is not None


@dataclasses.dataclass(frozen=True)
class Wording:
    """How a front-end names the parts of a pattern in a message: `prim` None for the command line
    and the page (options), the pattern's prim path for the stage reader and the fit (attributes)."""

    prim: str | None = None

    def field(self, name: str) -> str:
        """'--light' or '/UsdFogFit/ray1.usdfog:pattern:light' (`name`: light, samples; name: the
        option --name, or the prim itself)."""
        if self.prim is None:
            return f"--{name}"
        return self.prim if name == "name" else f"{self.prim}.usdfog:pattern:{name}"

    def points(self, points) -> str:
        """Points as the command line writes them ('3,4:3,4'), or as the stage holds them."""
        text = ":".join(",".join(f"{float(c):g}" for c in p) for p in points)
        return repr(text if len(text) <= 80 else text[:77] + "...")

    def error(self, message: str) -> Exception:
        """A malformed request's error: the command line's usage error (exit 2), the stage's
        SceneError (exit 4) where the stage holds it."""
        return UsageError(message) if self.prim is None else SceneError(message)


OPTIONS = Wording()


def attributes(prim: str) -> Wording:
    return Wording(prim)


@dataclasses.dataclass(frozen=True)
class Light:
    """What a ray's rule needs to know of a light prim: its kind, whether it has a position, where it
    projects in the scene image (None: behind the camera), or why usdfog does not render it."""

    kind: str
    local: bool = False
    pixel: tuple[float, float] | None = None
    skipped: str | None = None          # usdfog does not render it: why (Scene.skipped's reason)


def lights_of(scene, size: tuple[int, int]) -> dict[str, Light]:
    """The rule's view of a read scene's lights (usdfog.scene.Scene) at the scene image's `size`:
    those it renders, projected, and those it skipped, with the reason."""
    from . import camera as cam

    facts = {s.path: Light("skipped", skipped=s.reason) for s in scene.skipped}
    for light in scene.lights:
        pixel, _ = cam.light_pixel(scene.camera, *size, light)        # the one place a ray's start comes from
        facts[light.path] = Light(light.kind, light.local, pixel)
    return facts


LIGHT = "a light"       # Setup.prim_type's answer for a light prim


@dataclasses.dataclass(frozen=True)
class Setup:
    """What a new pattern is checked against. A None size is not checked (the target's size is not
    known before it can be read). `lights` maps the lights the scene reader saw to their facts, and
    `prim_type` says what any other path is (its prim's type name, LIGHT for a light prim, None: no
    such prim), for a ray's light."""

    scene_size: tuple[int, int] | None = None
    target_size: tuple[int, int] | None = None
    lights: Mapping[str, Light] = dataclasses.field(default_factory=dict)
    prim_type: Callable[[str], str | None] = lambda path: None
    taken: frozenset = frozenset()      # names of the patterns already there (and those added before)
    count: int = 0                      # how many patterns are there
    points: int = 0                     # their sample points in all


@dataclasses.dataclass(frozen=True)
class Request:
    """A pattern as a front-end was asked for it: points in pixels of their own image; `scene` is
    (start, end), a ray's start being its end (the fit puts it at the light); rings and samples
    already with the schema's fallbacks; `name` None or "" for the automatic one."""

    kind: str
    scene: tuple
    target: tuple
    rings: int
    samples: int
    light: str | None = None
    name: str | None = None


def check_pattern(request: Request, setup: Setup, wording: Wording = OPTIONS) -> str:
    """The pattern's name (the automatic one, `<kind><n>`, where none was given) when `request` may
    be added to a stage with `setup`; else the rule's UsageError or SceneError."""
    check_shape(request.kind, request.scene, request.target, request.rings, request.samples, wording)
    name = check_name(request.name, request.kind, setup.taken, wording)
    if request.kind == "ray":
        check_light(request.light, setup, attributes(f"{SETTINGS_PATH}/{name}") if wording.prim is None else wording,
                    option=wording.field("light"))
    check_inside(request.kind, request.scene, request.target, setup, wording)
    problem = limits.stage_size(setup.count + 1, setup.points + limits.pattern_points(
        request.kind, request.rings, request.samples))
    if problem:
        raise SceneError(f"{SETTINGS_PATH}: with this pattern, {problem}")
    return name


def check_shape(kind: str, scene, target, rings: int, samples: int, wording: Wording = OPTIONS):
    """The rules a pattern keeps on its own: a length on each image (a glow's centre
    and edge, a fog or ray line's ends: not one point; a ray's scene line starts at its light's
    projection, which the fit puts there, so only its end is its own), and no more sample points
    than usdfog.limits allows."""
    if kind not in KINDS:       # every front-end parsed it as one (typer's Enum, the page, the reader)
        raise ValueError(f"unknown pattern kind {kind!r}")
    for side, (start, end) in (("scene", scene), ("target", target)):
        if side == "scene" and kind == "ray":
            continue
        if tuple(map(float, start)) == tuple(map(float, end)):
            if wording.prim is None:
                raise wording.error(f"--{side}: {wording.points((start, end))}: {NO_LENGTH}")
            raise wording.error(f"{wording.prim}: usdfog:pattern:{side}:start and usdfog:pattern:{side}:end are "
                             f"both {wording.points((start,))}: {NO_LENGTH}")
    problem = limits.pattern_size(kind, rings, samples)
    if problem:
        raise wording.error(f"{wording.field('samples') if wording.prim is None else wording.prim}: {problem}")


def check_name(name: str | None, kind: str, taken, wording: Wording = OPTIONS) -> str:
    """A pattern's prim name: `name`, a valid prim name not `taken`, or without one the first
    `<kind><n>` not taken."""
    if name is None or name == "":
        return next(f"{kind}{i}" for i in range(1, limits.MAX_PATTERNS + len(taken) + 2) if f"{kind}{i}" not in taken)
    if not valid_name(name):
        raise SceneError(f"{wording.field('name')} {_shown(name)}: {BAD_NAME}")
    if name in taken:
        raise SceneError(f"{SETTINGS_PATH}/{name}: a pattern of that name exists; remove it first or choose "
                         "another --name")
    return name


def check_light(light, setup: Setup, wording: Wording, option: str):
    """A ray's light: a light prim usdfog renders, with a position, in front of the camera (a ray
    starts at its projection). `option` names the reference (`--light`, or the pattern's
    `usdfog:pattern:light`), `wording` the pattern."""
    if light is None:
        raise UsageError(f"{option}: a ray pattern needs --light PRIM")
    if not isinstance(light, str):
        raise UsageError(f"{option} {_shown(light)}: no such prim")
    facts = rendered_light(light, setup, option)
    if not facts.local:
        raise SceneError(f"{wording.prim}: a ray pattern needs a light with a position, {light} is a "
                         f"{facts.kind} light")
    if facts.pixel is None:
        raise SceneError(f"{wording.prim}: light {light} is behind the camera")
    return facts


def rendered_light(light: str, setup: Setup, option: str) -> Light:
    """A light usdfog renders (`setup.lights`), for a ray (check_light) or to fit (check_fit_lights):
    otherwise refused, naming `option` and what `light` is (`setup.prim_type`)."""
    facts = setup.lights.get(light)
    if facts is None:
        kind = setup.prim_type(light)
        if kind is None:
            raise SceneError(f"{option} {_shown(light)[1:-1]}: no such prim")
        if kind == LIGHT:       # one the scene reader passed over (under an invisible parent)
            raise SceneError(f"{option} {light}: not a light usdfog renders")
        raise SceneError(f"{option} {light}: is a {kind or 'typeless prim'}, not a light")
    if facts.skipped is not None:
        raise SceneError(f"{option} {light}: not a light usdfog renders ({facts.skipped})")
    return facts


def check_fit_lights(lights, setup: Setup, option: str = "--fit-light") -> tuple[str, ...]:
    """The lights a fit fits (`pattern settings --fit-light`, the page's, usdfog:fit:lights): each a
    light usdfog renders; returned once each, in order. `option` names them in a refusal."""
    for light in lights:
        rendered_light(light, setup, option)
    return tuple(dict.fromkeys(lights))


def ray_target_start(light, setup: Setup, prim: str) -> tuple[float, float]:
    """A ray line's target start where none is given (`pattern add ray --target EX,EY`): its light's
    pixel in the scene image (camera.light_pixel, where the fit puts the scene start), which is the
    target's pixel only where the target shows the shot's own view: a target of the scene image's size.
    `prim` is the pattern's prim path, which a refusal names."""
    need = (f"--target: {prim}: without a start it starts at {light}'s pixel, which needs the target image to "
            "show the scene's own view")
    if setup.target_size is None:
        raise UsageError(f"{need}; no readable target image is set (`usdfog pattern settings --target-image`): "
                         "give X0,Y0:X1,Y1")
    if setup.scene_size is not None and tuple(setup.target_size) != tuple(setup.scene_size):
        raise UsageError(f"{need}; the target is {setup.target_size[0]}x{setup.target_size[1]}, the scene image "
                         f"{setup.scene_size[0]}x{setup.scene_size[1]}: give X0,Y0:X1,Y1")
    return check_light(light, setup, attributes(f"--light {light}"), option="--light").pixel


def check_inside(kind: str, scene, target, setup: Setup, wording: Wording = OPTIONS):
    """A pattern's own points inside their images (a ray's scene start is its light's, not its own;
    a glow's circles may reach beyond: the samples outside are dropped by the fit)."""
    for side, points, size in (("scene", scene, setup.scene_size), ("target", target, setup.target_size)):
        if size is None:
            continue
        w, h = size
        for end, (x, y) in zip(("start", "end"), points):
            if side == "scene" and kind == "ray" and end == "start":
                continue
            if not (0 <= x <= w and 0 <= y <= h):
                if wording.prim is None:      # the option names the image
                    raise wording.error(f"--{side}: point {x:g},{y:g} lies outside its image ({w}x{h})")
                raise wording.error(f"{wording.prim}.usdfog:pattern:{side}:{end}: point {x:g},{y:g} lies outside "
                                    f"the {side} image ({w}x{h})")


def check_weights(alpha: float, beta: float, where: str = SETTINGS_PATH):
    """The fit's weights of E_fog and E_glow: each >= 0 (the command line's and the page's options
    say so in their own ranges), not both 0."""
    if alpha + beta == 0:
        raise SceneError(f"{where}: usdfog:fit:alpha and usdfog:fit:beta must not both be 0")


def _shown(value, width: int = 80) -> str:
    """A value in a message: its repr, cut to `width` characters (a page's request may hold a
    megabyte, a message is one line)."""
    text = repr(value)
    return text if len(text) <= width else text[:width - 3] + "..."
