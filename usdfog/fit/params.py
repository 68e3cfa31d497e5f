"""The fit's parameters: one named map of bounded values, and the bounded vector the optimiser sees.

The thesis' X is (sigma_t, rho, L_m) plus intensity and RGB colour per fitted light, 3 + 4L numbers.
(intensity, colour) and (s * intensity, colour / s) render identically, so a light is fitted as
its emission L = intensity * 2^exposure * color (* blackbody): a scale and two colour log-ratios,
3 + 3L numbers with no flat valley.

Each parameter has an internal coordinate z of about unit "natural" size, with the parameter's
bounds as a box in z (the optimisers take them natively, so a parameter can sit on a bound and leave
it, and its derivative never vanishes there):

- asinh: x = s sinh z for quantities >= 0 (extinction, ambient, emission scale): linear below the
  working scale s, so a value that starts at 0 can leave it, and logarithmic above it (relative steps).
- linear: x = s z (albedo in [0, 1] with s = 1/2; colour log-ratios with s = 1).

A parameter's *working scale* at x is what its uncertainty is judged against (determinacy.py): the
size of dx per unit of z, hypot(x, s) for asinh (relative above s, absolute below: it does not vanish
at 0), s for linear. Internal units are working units, so the Jacobian in z is the Jacobian in them.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..scene import ALBEDO, AMBIENT, DENSITY_SCALE, EXTINCTION, Fitted, Light, Medium, Scene

RATIO_BOUND = math.log(1e4)     # colour channels within 1e4 of each other
COLOR_FLOOR = 1e-4              # a zero channel is taken as this fraction of the largest
EMISSION_RANGE = 1e5            # an emission's upper bound, in units of its working scale
AMBIENT_RANGE = 1e4             # the same for L_m (its scale: 1% of the target's mean brightness)


def extinction_range(medium: Medium) -> tuple[float, float]:
    """(working scale, upper bound) of sigma_t for a fog box: optical depth 0.1 and 50 across its
    diagonal, so the map is the same whatever the scene's units. A density grid's sigma_t is a scale
    on its density: the depths are for its mean density (1 where the grid is all 0)."""
    corners = medium.world_from_box[:3, :3] @ (medium.box_max - medium.box_min)
    diagonal = float(np.linalg.norm(corners))
    if medium.grid is not None:
        diagonal *= float(np.mean(medium.grid.values, dtype=np.float64)) or 1.0
    return 0.1 / diagonal, 50.0 / diagonal


def visible(medium: Medium) -> Medium:
    """The medium with fog thick enough to see (optical depth >= 1 across its box) and albedo >= 0.5:
    in clear air nothing responds to albedo or ambient, so probes (the step choice) are made here."""
    scale, _ = extinction_range(medium)
    return medium.with_values(max(medium.extinction, 10.0 * scale), max(medium.albedo, 0.5), medium.ambient)


@dataclasses.dataclass(frozen=True)
class Parameter:
    name: str                   # "<prim path>.<attribute>"
    value: float                # physical value
    lower: float
    upper: float
    transform: str              # "asinh" | "linear"
    scale: float = 1.0          # the working scale s (see the module's docstring)
    vary: bool = True
    log: bool = False           # the value is a logarithm (a colour ratio's): its sigma is relative already

    def to_internal(self, x: float) -> float:
        x = min(max(float(x), self.lower), self.upper)
        return math.asinh(x / self.scale) if self.transform == "asinh" else x / self.scale

    def from_internal(self, z: float) -> float:
        x = self.scale * (math.sinh(min(max(z, -700.0), 700.0)) if self.transform == "asinh" else z)
        return min(max(x, self.lower), self.upper)

    def relative(self, sigma: float) -> float:
        """A physical 1-sigma as a fraction of the value (inf at 0)."""
        if self.log:
            return sigma
        return sigma / abs(self.value) if self.value else math.inf

    def derivative(self, z: float) -> float:
        """dx/dz (0 where from_internal clamps)."""
        x = self.scale * (math.sinh(min(max(z, -700.0), 700.0)) if self.transform == "asinh" else z)
        if not self.lower <= x <= self.upper:
            return 0.0
        return self.scale * math.cosh(min(max(z, -700.0), 700.0)) if self.transform == "asinh" else self.scale

    @property
    def bounds(self) -> tuple[float, float]:
        """The bounds in internal coordinates."""
        return self.to_internal(self.lower), self.to_internal(self.upper)


def ratios(emission: np.ndarray) -> tuple[float, float, float]:
    """(mean, log r/g, log b/g) of an RGB emission; channels floored at COLOR_FLOOR of the largest."""
    e = np.maximum(np.asarray(emission, dtype=np.float64), 0.0)
    top = e.max()
    if top <= 0:
        return 0.0, 0.0, 0.0
    e = np.maximum(e, COLOR_FLOOR * top)
    return float(e.mean()), math.log(e[0] / e[1]), math.log(e[2] / e[1])


def _emission(mean: float, log_rg: float, log_bg: float) -> np.ndarray:
    rgb = np.array([math.exp(log_rg), 1.0, math.exp(log_bg)])
    return rgb * (mean / rgb.mean())


def _emission_jacobian(mean: float, log_rg: float, log_bg: float) -> np.ndarray:
    """d emission (RGB) / d (mean, log r/g, log b/g): (3, 3)."""
    rgb = np.array([math.exp(log_rg), 1.0, math.exp(log_bg)])
    m = rgb.mean()
    J = np.empty((3, 3))
    J[:, 0] = rgb / m
    for column, channel in ((1, 0), (2, 2)):      # d rgb / d log: rgb[channel] in that channel
        d_rgb = np.zeros(3)
        d_rgb[channel] = rgb[channel]
        J[:, column] = mean * (d_rgb * m - rgb * rgb[channel] / 3.0) / m ** 2
    return J


def emission_names(light_path: str) -> tuple[str, str, str]:
    return f"{light_path}.emission", f"{light_path}.emission:r/g", f"{light_path}.emission:b/g"


def medium_attributes(medium: Medium) -> tuple[Fitted, Fitted, Fitted]:
    """The attributes the fog's three parameters are written to: sigma_t is usdfog:extinction, or
    in a density grid's fog the grid's scale, usdfog:density:scale."""
    return (DENSITY_SCALE if medium.grid is not None else EXTINCTION), ALBEDO, AMBIENT


def medium_names(medium: Medium) -> tuple[str, str, str]:
    """The fog's three parameters' names (medium_attributes)."""
    return tuple(a.parameter(medium.path) for a in medium_attributes(medium))


@dataclasses.dataclass(frozen=True)
class ParameterSpace:
    """Maps internal vectors to full scene values. `parameters` is the named map (ordered)."""

    scene: Scene
    parameters: tuple[Parameter, ...]
    fitted_lights: tuple[int, ...]   # indices into scene.lights

    @classmethod
    def build(cls, scene: Scene, fit_lights: tuple[str, ...], *, ambient_scale: float,
              emission_scales: dict[str, float] | None = None) -> "ParameterSpace":
        """The space of `scene`'s medium and `fit_lights`, valued at the stage. Working scales:
        sigma_t from the fog box (extinction_range), L_m `ambient_scale`, each light's emission
        `emission_scales[path]` where given (the brightness the target shows), else 1% of the
        stage's; none depends on a value that may be 0. A medium that traces multiple scattering has
        no L_m to fit (scene.Medium.ambient_term)."""
        params: list[Parameter] = []
        medium = scene.medium
        if medium is not None:
            scale, upper = extinction_range(medium)
            ext, alb, amb = medium_names(medium)
            params += [Parameter(ext, medium.extinction, 0.0, upper, "asinh", scale),
                       Parameter(alb, medium.albedo, 0.0, 1.0, "linear", 0.5)]
            if not medium.multiple:
                params.append(Parameter(amb, medium.ambient, 0.0, max(AMBIENT_RANGE * ambient_scale, 10 * medium.ambient),
                                        "asinh", ambient_scale))
        indices = tuple(i for i, l in enumerate(scene.lights) if l.path in fit_lights)
        for i in indices:
            light = scene.lights[i]
            mean, rg, bg = ratios(light.emission)
            scale = (emission_scales or {}).get(light.path) or (1e-2 * mean if mean > 0 else 1.0)
            names = emission_names(light.path)
            params += [Parameter(names[0], mean, 0.0, max(EMISSION_RANGE * scale, 10 * mean), "asinh", scale),
                       Parameter(names[1], rg, -RATIO_BOUND, RATIO_BOUND, "linear", log=True),
                       Parameter(names[2], bg, -RATIO_BOUND, RATIO_BOUND, "linear", log=True)]
        return cls(scene, tuple(params), indices)

    # -- the named map -----------------------------------------------------------------------------

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.parameters]

    @property
    def varying(self) -> list[Parameter]:
        return [p for p in self.parameters if p.vary]

    def values(self, z: np.ndarray | None = None) -> dict[str, float]:
        """Physical values of every parameter, with the varying ones at internal vector z (default:
        where they are)."""
        out = {p.name: p.value for p in self.parameters}
        if z is not None:
            for p, zi in zip(self.varying, z):
                out[p.name] = p.from_internal(zi)
        return out

    def with_values(self, values: dict[str, float]) -> "ParameterSpace":
        params = tuple(dataclasses.replace(p, value=float(values.get(p.name, p.value))) for p in self.parameters)
        return dataclasses.replace(self, parameters=params)

    def hold(self, names, values: dict[str, float] | None = None) -> "ParameterSpace":
        """A copy with exactly `names` held (at `values` where given, else where they are); the rest vary."""
        values = values or {}
        params = tuple(dataclasses.replace(p, vary=p.name not in names, value=values.get(p.name, p.value))
                       for p in self.parameters)
        return dataclasses.replace(self, parameters=params)

    # -- internal vectors --------------------------------------------------------------------------

    def initial(self) -> np.ndarray:
        return np.array([p.to_internal(p.value) for p in self.varying])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = zip(*(p.bounds for p in self.varying)) if self.varying else ((), ())
        return np.array(lo, dtype=np.float64), np.array(hi, dtype=np.float64)

    def quantity_jacobian(self, z: np.ndarray) -> np.ndarray:
        """d (sigma_t, rho, L_m, then each fitted light's emission R, G, B) / dz, the quantities
        trials.Trials.radiance_and_jacobian differentiates the radiance by: (3 + 3 len(fitted_lights), len(z))."""
        values = self.values(z)
        column = {p.name: k for k, p in enumerate(self.varying)}
        dx = {p.name: p.derivative(zi) for p, zi in zip(self.varying, z)}
        J = np.zeros((3 + 3 * len(self.fitted_lights), len(z)))
        if self.scene.medium is not None:
            for row, name in enumerate(medium_names(self.scene.medium)):
                if name in column:
                    J[row, column[name]] = dx[name]
        for a, i in enumerate(self.fitted_lights):
            names = emission_names(self.scene.lights[i].path)
            block = _emission_jacobian(*(values[n] for n in names))
            for k, name in enumerate(names):
                if name in column:
                    J[3 + 3 * a:6 + 3 * a, column[name]] = block[:, k] * dx[name]
        return J

    def scene_values(self, values: dict[str, float]) -> tuple[Medium | None, tuple[Light, ...]]:
        """The medium and the lights the renderer takes, for physical parameter values."""
        medium = self.scene.medium
        if medium is not None:
            ext, alb, amb = medium_names(medium)
            medium = medium.with_values(values[ext], values[alb], values.get(amb, 0.0 if medium.multiple else medium.ambient))
        lights = list(self.scene.lights)
        for i in self.fitted_lights:
            lights[i] = with_emission(lights[i], _emission(*(values[n] for n in emission_names(lights[i].path))))
        return medium, tuple(lights)


def with_emission(light: Light, emission: np.ndarray) -> Light:
    """The light with UsdLux attributes that give `emission`, keeping its exposure and colour
    temperature: colour normalised to a largest channel of 1, intensity carrying the scale."""
    base = np.asarray(light.temperature_rgb) * 2.0 ** light.exposure
    color = np.asarray(emission, dtype=np.float64) / base
    top = color.max()
    if top <= 0:
        return light.with_emission(0.0, light.color)
    return light.with_emission(top, color / top)
