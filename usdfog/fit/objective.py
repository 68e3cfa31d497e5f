"""The thesis' objective (Eq. 4.2-4.4), O = alpha E_fog + beta E_light, as a residual vector r with
O = |r|^2, on display-referred colours. What it fixes in the thesis, and why:

- Hue on the circle, and hue where it is undefined: E_light compares (V, C cos 2piH, C sin 2piH),
  HSV's value and its chroma vector (C = max - min = S V). Its squared difference is
  dV^2 + dC^2 + 2 C_t C_s (1 - cos 2pi dH): red at 0 and 1 meet, and hue weighs nothing where
  either colour is grey or black, so noise in an undefined hue cannot pull the fit.
- Clipped highlights in LDR targets: a clipped target sample says only "at least this bright". Its
  residual is min(V_s - V_t, 0) (one-sided, no chroma term); clipped fog-line samples are dropped,
  since their saturation is unknown.
- Saturation noise: S = C / V amplifies a pixel's noise by 1/V, so dark fog-line samples (a night
  road) would outweigh everything. Each saturation difference is weighted by the target's V (its
  inverse noise); a sample at V = 1 counts as in the thesis. Black ones (V < 1/255) are dropped.
Each term is a weighted mean (pattern weights), so alpha and beta weigh the two terms, not their
sample counts.

The thesis compares features that carry over from a reference of another scene: a fog line's
saturation says how much haze there is whatever the surfaces' brightness. A target that shows this
shot's own view (a plate, a render) carries more: colour `rgb` compares the display RGB of every
sample (clipped ones one-sided, as above), least squares under the target's pixel noise. On the
stability suite's noisy targets that leaves 3-4x less uncertainty in every parameter
(docs/stability.md).
"""

from __future__ import annotations

import dataclasses

import numpy as np

DARK = 1.0 / 255.0


def hsv(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hue in [0, 1), saturation, value of RGB (..., 3); hue 0 and saturation 0 where undefined."""
    rgb = np.asarray(rgb, dtype=np.float64)
    v = rgb.max(axis=-1)
    c = v - rgb.min(axis=-1)
    s = np.where(v > 0, c / np.where(v > 0, v, 1.0), 0.0)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    safe = np.where(c > 0, c, 1.0)
    h = np.where(v == r, (g - b) / safe, np.where(v == g, 2.0 + (b - r) / safe, 4.0 + (r - g) / safe))
    h = np.where(c > 0, (h / 6.0) % 1.0, 0.0)
    return h, s, v


def light_features(rgb: np.ndarray) -> np.ndarray:
    """(V, C cos 2piH, C sin 2piH) per colour (..., 3)."""
    h, s, v = hsv(rgb)
    c = s * v
    return np.stack([v, c * np.cos(2 * np.pi * h), c * np.sin(2 * np.pi * h)], axis=-1)


@dataclasses.dataclass(frozen=True)
class Objective:
    """Residuals of scene-image samples against fixed target samples.

    fog: boolean mask over samples (True: fog line, False: glow or ray line); weights per sample;
    target: display-referred target colours (N, 3); clipped: target samples at the LDR ceiling.
    """

    fog: np.ndarray
    weights: np.ndarray
    target: np.ndarray
    clipped: np.ndarray
    alpha: float = 1.0
    beta: float = 1.0
    colour: str = "hsv"          # "hsv": the thesis' features; "rgb": display RGB on every sample

    def __post_init__(self):
        h, s, v = hsv(self.target)
        # rgb compares every unclipped fog sample's colour (the dark ones' too: its noise is uniform);
        # hsv their saturation, which is noise where V is black.
        fog_ok = self.fog & ~self.clipped & ((v >= DARK) if self.colour == "hsv" else True)
        object.__setattr__(self, "_fog_ok", fog_ok)
        object.__setattr__(self, "_target_s", s)
        object.__setattr__(self, "_target_v", v)
        object.__setattr__(self, "_target_light", light_features(self.target))
        w_fog = np.where(fog_ok, self.weights, 0.0)
        w_light = np.where(~self.fog, self.weights, 0.0)
        scale_fog = self.alpha / w_fog.sum() if w_fog.sum() > 0 else 0.0
        scale_light = self.beta / w_light.sum() if w_light.sum() > 0 else 0.0
        object.__setattr__(self, "_sqrt_fog", np.sqrt(w_fog * scale_fog))
        object.__setattr__(self, "_sqrt_light", np.sqrt(w_light * scale_light))

    @property
    def size(self) -> int:
        return len(self.weights)

    @property
    def owners(self) -> np.ndarray:
        """The sample each residual belongs to, in `residuals`' order."""
        per_fog = 1 if self.colour == "hsv" else 3
        return np.concatenate([np.repeat(np.flatnonzero(self._fog_ok), per_fog), np.repeat(np.flatnonzero(~self.fog), 3)])

    def sample_derivatives(self, scene: np.ndarray, h: float = 1e-7) -> np.ndarray:
        """d residual / d its own sample's display R, G, B: (R, 3), by central differences (every
        residual reads one sample, so one perturbation per channel serves them all)."""
        out = np.empty((len(self.owners), 3))
        for c in range(3):
            step = np.zeros(3)
            step[c] = h
            out[:, c] = (self.residuals(scene + step) - self.residuals(scene - step)) / (2 * h)
        return out

    def residuals(self, scene: np.ndarray) -> np.ndarray:
        """r (fog samples first, then 3 per light sample) for display-referred scene samples (N, 3)."""
        _, s, v = hsv(scene)
        if self.colour == "rgb":
            r_fog = (self._sqrt_fog[:, None] * (scene - self.target))[self._fog_ok].ravel()
            diff = scene - self.target
        else:
            r_fog = (self._sqrt_fog * self._target_v * (s - self._target_s))[self._fog_ok]
            diff = light_features(scene) - self._target_light
        clipped = self.clipped & ~self.fog
        diff[clipped, 0] = np.minimum(v[clipped] - self._target_v[clipped], 0.0)
        diff[clipped, 1:] = 0.0
        r_light = (self._sqrt_light[:, None] * diff)[~self.fog].ravel()
        return np.concatenate([r_fog, r_light])
