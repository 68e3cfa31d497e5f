"""The fit's parameters: one named map of bounded values, and the unbounded vector the optimiser sees.

The thesis' X is (sigma_t, rho, L_m) plus intensity and RGB colour per fitted light, 3 + 4L numbers.
(intensity, colour) and (s * intensity, colour / s) render identically, so a light is fitted as
its emission L = intensity * 2^exposure * color (* blackbody): a scale and two colour log-ratios,
3 + 3L numbers with no flat valley. Internal coordinates z, each of unit "natural" size:

- asinh: x = s |sinh z| for quantities >= 0 (extinction, ambient, emission scale): linear near 0,
  so a value that starts at 0 can leave it, and logarithmic above s, so steps are relative.
- sin: x = lo + (hi - lo)(1 + sin z)/2 for albedo in [0, 1] (MINUIT's bounded transform).
- linear: x = z, for colour log-ratios.
Upper bounds are kept by clamping with a penalty residual (`penalty`), not by clipping the simplex.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .scene import Light, Medium, Scene

RATIO_BOUND = math.log(1e4)     # colour channels within 1e4 of each other
COLOR_FLOOR = 1e-4              # a zero channel is taken as this fraction of the largest


def extinction_range(medium: Medium) -> tuple[float, float]:
    """(asinh scale, upper bound) of sigma_t for a fog box: optical depth 0.1 and 50 across its
    diagonal, so the map is the same whatever the scene's units."""
    corners = medium.world_from_box[:3, :3] @ (medium.box_max - medium.box_min)
    diagonal = float(np.linalg.norm(corners))
    return 0.1 / diagonal, 50.0 / diagonal


def visible(medium: Medium) -> Medium:
    """The medium with fog thick enough to see (optical depth >= 1 across its box) and albedo >= 0.5:
    in clear air nothing responds to albedo or ambient, so starts and probes are made here."""
    scale, _ = extinction_range(medium)
    return medium.with_values(max(medium.extinction, 10.0 * scale), max(medium.albedo, 0.5), medium.ambient)


@dataclasses.dataclass(frozen=True)
class Parameter:
    name: str                   # "<prim path>.<attribute>"
    value: float                # physical value
    lower: float
    upper: float
    transform: str              # "asinh" | "sin" | "linear"
    scale: float = 1.0          # asinh: the value below which steps are absolute
    vary: bool = True

    def to_internal(self, x: float) -> float:
        x = min(max(x, self.lower), self.upper)
        if self.transform == "asinh":
            return math.asinh(x / self.scale)
        if self.transform == "sin":
            return math.asin(2.0 * (x - self.lower) / (self.upper - self.lower) - 1.0)
        return x

    def from_internal(self, z: float) -> float:
        if self.transform == "asinh":
            return self.scale * abs(math.sinh(min(max(z, -700.0), 700.0)))
        if self.transform == "sin":
            return self.lower + (self.upper - self.lower) * (1.0 + math.sin(z)) / 2.0
        return z

    def excess(self, z: float) -> float:
        """How far z lies beyond the upper (or, for linear, lower) bound, in internal units."""
        if self.transform == "sin":
            return 0.0
        hi = self.to_internal(self.upper)
        lo = self.to_internal(self.lower) if self.transform == "linear" else -math.inf
        return max(z - hi, lo - z, 0.0)


def _ratios(emission: np.ndarray) -> tuple[float, float, float]:
    e = np.maximum(np.asarray(emission, dtype=np.float64), 0.0)
    top = e.max()
    if top <= 0:
        return 0.0, 0.0, 0.0
    e = np.maximum(e, COLOR_FLOOR * top)
    return float(e.mean()), math.log(e[0] / e[1]), math.log(e[2] / e[1])


def _emission(mean: float, log_rg: float, log_bg: float) -> np.ndarray:
    rgb = np.array([math.exp(log_rg), 1.0, math.exp(log_bg)])
    return rgb * (mean / rgb.mean())


@dataclasses.dataclass
class ParameterSpace:
    """Maps internal vectors to full scene values. `parameters` is the named map (ordered)."""

    scene: Scene
    parameters: list[Parameter]
    fitted_lights: tuple[int, ...]   # indices into scene.lights

    @classmethod
    def build(cls, scene: Scene, fit_lights: tuple[str, ...], *, ambient_scale: float = 1e-3,
              colors: dict[str, np.ndarray] | None = None) -> "ParameterSpace":
        params: list[Parameter] = []
        medium = scene.medium
        if medium is not None:
            scale, upper = extinction_range(medium)
            p = medium.path
            params += [
                Parameter(f"{p}.usdfog:extinction", medium.extinction, 0.0, upper, "asinh", scale),
                Parameter(f"{p}.usdfog:albedo", medium.albedo, 0.0, 1.0, "sin"),
                # Up to 100 times the target's mean brightness (ambient_scale is 1% of it).
                Parameter(f"{p}.usdfog:ambient", medium.ambient, 0.0, max(1e4 * ambient_scale, 10 * medium.ambient),
                          "asinh", ambient_scale),
            ]
        indices = tuple(i for i, l in enumerate(scene.lights) if l.path in fit_lights)
        for i in indices:
            light = scene.lights[i]
            emission = light.emission
            if colors and light.path in colors:   # the colour from the target, at the stage's brightness
                c = np.asarray(colors[light.path], dtype=np.float64)
                emission = c / max(c.mean(), 1e-30) * max(float(np.mean(emission)), 0.0)
            mean, rg, bg = _ratios(emission)
            scale = 1e-2 * mean if mean > 0 else 1.0
            params += [  # up to a thousand times the stage's emission
                Parameter(f"{light.path}.emission", mean, 0.0, 1e5 * scale, "asinh", scale),
                Parameter(f"{light.path}.emission:r/g", rg, -RATIO_BOUND, RATIO_BOUND, "linear"),
                Parameter(f"{light.path}.emission:b/g", bg, -RATIO_BOUND, RATIO_BOUND, "linear"),
            ]
        return cls(scene, params, indices)

    # -- the named map -----------------------------------------------------------------------------

    @property
    def varying(self) -> list[Parameter]:
        return [p for p in self.parameters if p.vary]

    def hold(self, names, values: dict[str, float] | None = None) -> "ParameterSpace":
        """A copy with `names` held (at `values` where given, else at their current value)."""
        values = values or {}
        params = [dataclasses.replace(p, vary=False, value=values.get(p.name, p.value)) if p.name in names else p
                  for p in self.parameters]
        return dataclasses.replace(self, parameters=params)

    def with_values(self, values: dict[str, float]) -> "ParameterSpace":
        params = [dataclasses.replace(p, value=values.get(p.name, p.value)) for p in self.parameters]
        return dataclasses.replace(self, parameters=params)

    # -- internal vectors --------------------------------------------------------------------------

    def initial(self) -> np.ndarray:
        return np.array([p.to_internal(p.value) for p in self.varying])

    def values(self, z: np.ndarray) -> dict[str, float]:
        """Physical values of every parameter for the internal vector of the varying ones."""
        out = {p.name: p.value for p in self.parameters}
        for p, zi in zip(self.varying, z):
            out[p.name] = min(p.from_internal(zi), p.upper) if p.transform != "linear" else \
                min(max(zi, p.lower), p.upper)
        return out

    def penalty(self, z: np.ndarray) -> float:
        return float(sum(p.excess(zi) for p, zi in zip(self.varying, z)))

    def scene_values(self, values: dict[str, float]) -> tuple[Medium | None, tuple[Light, ...]]:
        """The medium and the lights the renderer takes, for physical parameter values."""
        medium = self.scene.medium
        if medium is not None:
            p = medium.path
            medium = medium.with_values(values[f"{p}.usdfog:extinction"], values[f"{p}.usdfog:albedo"],
                                        values[f"{p}.usdfog:ambient"])
        lights = list(self.scene.lights)
        for i in self.fitted_lights:
            light = lights[i]
            e = _emission(values[f"{light.path}.emission"], values[f"{light.path}.emission:r/g"],
                          values[f"{light.path}.emission:b/g"])
            lights[i] = with_emission(light, e)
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
