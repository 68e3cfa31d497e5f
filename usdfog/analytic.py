"""Closed forms the renderer is checked against.

Lambert's polygon formula (`polygon_cosine`): the irradiance a uniform Lambertian polygon of
luminance L gives a point, E = L x (the integral of cos over the polygon's solid angle); the tests
and benchmarks/area_lights.py check rect lights and a dome's shadows against it.

Closed-form single scattering ("airlight") of an isotropic point light in a homogeneous medium.

Sun, Ramamoorthi, Narasimhan & Nayar, "A Practical Analytic Single Scattering Model for Real Time
Rendering", SIGGRAPH 2005, with the thesis' (sigma_t, rho): for a ray o + t w (|w| = 1) and a light
of radiant intensity I at p, both inside the medium,

    L(t0, t1) = integral_{t0}^{t1} rho sigma_t / (4 pi) I exp(-sigma_t (t + d(t))) / d(t)^2 dt
              = A0 [F(A1, xi(t1)) - F(A1, xi(t0))],
    A0 = rho sigma_t^2 I exp(-T cos g) / (2 pi T sin g),   A1 = T sin g,   T = sigma_t |p - o|,
    xi(t) = pi/4 + atan((sigma_t t - T cos g) / (T sin g)) / 2,
    F(u, v) = integral_0^v exp(-u tan s) ds = Im{ exp(-iu) [E1(-iu) - E1(u (tan v - i))] },

where g is the angle between w and p - o. The view transmittance is measured from o: multiply by
exp(sigma_t t_enter) when the medium starts at t_enter > 0. ../shared/INVERSE.md section 1.
"""

from __future__ import annotations

import numpy as np
from scipy import special


def polygon_cosine(points, normal, corners) -> np.ndarray:
    """Lambert's formula: the integral of cos (to `normal`) over the solid angle of the polygon
    `corners` (K, 3), seen from each of `points` (N, 3), the polygon wholly above their tangent
    plane: 1/2 |sum over edges of angle_i (normal . unit(g_i x g_i+1))|, g_i unit vectors to the corners."""
    g = np.asarray(corners, np.float64)[None, :, :] - np.asarray(points, np.float64)[:, None, :]
    g /= np.linalg.norm(g, axis=2, keepdims=True)
    total = np.zeros(len(g))
    for i in range(g.shape[1]):
        a, b = g[:, i], g[:, (i + 1) % g.shape[1]]
        c = np.cross(a, b)
        c /= np.linalg.norm(c, axis=1, keepdims=True)
        total += np.arccos(np.clip((a * b).sum(axis=1), -1.0, 1.0)) * (c @ np.asarray(normal, np.float64))
    return np.abs(total) / 2


def F(u, v):
    """Sun et al.'s special function, exact through the complex exponential integral."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    return (np.exp(-1j * u) * (special.exp1(-1j * u) - special.exp1(u * (np.tan(v) - 1j)))).imag


def airlight(sigma_t, albedo, intensity, origin, direction, light, t0, t1):
    """In-scattered radiance along o + t w for t in [t0, t1], view transmittance counted from o.

    Vectorised over rays: origin, direction (unit) (N, 3); t0, t1 (N,); intensity scalar or (3,)
    (then the result is (N, 3)). The light is at `light` (3,). Rays through the light diverge.
    """
    o = np.atleast_2d(np.asarray(origin, dtype=np.float64))
    w = np.atleast_2d(np.asarray(direction, dtype=np.float64))
    to_light = np.asarray(light, dtype=np.float64) - o
    dist = np.linalg.norm(to_light, axis=1)
    cos_g = np.einsum("ij,ij->i", to_light, w) / dist
    sin_g = np.sqrt(np.maximum(1.0 - cos_g * cos_g, 1e-300))
    intensity = np.asarray(intensity, dtype=np.float64)
    if sigma_t <= 0.0:
        return np.zeros(o.shape[:1] + intensity.shape)
    T = sigma_t * dist
    A0 = albedo * sigma_t ** 2 * np.exp(-T * cos_g) / (2.0 * np.pi * T * sin_g)
    A1 = T * sin_g

    def xi(t):
        return np.pi / 4 + 0.5 * np.arctan((sigma_t * np.asarray(t) - T * cos_g) / (T * sin_g))

    scalar = A0 * (F(A1, xi(t1)) - F(A1, xi(t0)))
    return scalar[:, None] * intensity if intensity.ndim else scalar * intensity
