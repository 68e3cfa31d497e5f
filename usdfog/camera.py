"""Camera maths on plain data: conformed windows, primary rays, projection.

Image pixels: x to the right, y down, origin at the top-left corner of the
top-left pixel; pixel (i, j) has its centre at (i + 0.5, j + 0.5).
UsdGeom cameras look down -Z with +Y up. The window is the image rectangle
on the plane at distance 1 (perspective, tan space) or in scene units
(orthographic), as Gf.Frustum.GetWindow() gives it.
"""

from __future__ import annotations

import numpy as np

from .scene import Camera

# Lens and filmback values are in tenths of a scene unit (UsdGeom_CameraUnits).
APERTURE_UNIT = 0.1

MAX_SIDE = 16384      # pixels: the largest image side usdfog renders or fits against

CONFORM_POLICIES = ("expandAperture", "cropAperture", "adjustApertureWidth",
                    "adjustApertureHeight", "adjustPixelAspectRatio")


def default_resolution(camera: Camera, width: int = 600) -> tuple[int, int]:
    """The stage's RenderSettings resolution where it authors one, else `width` pixels wide at the
    camera's aperture aspect."""
    if camera.render_resolution is not None:
        return camera.render_resolution
    return width, max(1, round(width / camera.aperture_aspect))


def conformed_apertures(camera: Camera, width: int, height: int) -> tuple[float, float]:
    """Apertures conformed to the image aspect, as UsdRender's policies say."""
    h_ap, v_ap = camera.horizontal_aperture, camera.vertical_aperture
    image_aspect = width / height
    policy = camera.conform_policy
    wider = image_aspect > h_ap / v_ap
    if policy == "expandAperture":
        policy = "adjustApertureWidth" if wider else "adjustApertureHeight"
    elif policy == "cropAperture":
        policy = "adjustApertureHeight" if wider else "adjustApertureWidth"
    if policy == "adjustApertureWidth":
        h_ap = v_ap * image_aspect
    elif policy == "adjustApertureHeight":
        v_ap = h_ap / image_aspect
    return h_ap, v_ap


def window(camera: Camera, width: int, height: int) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) of the conformed image window."""
    h_ap, v_ap = conformed_apertures(camera, width, height)
    h_off, v_off = camera.horizontal_aperture_offset, camera.vertical_aperture_offset
    scale = 1.0 / camera.focal_length if camera.projection == "perspective" else APERTURE_UNIT
    return ((h_off - h_ap / 2) * scale, (h_off + h_ap / 2) * scale,
            (v_off - v_ap / 2) * scale, (v_off + v_ap / 2) * scale)


def primary_rays(camera: Camera, width: int, height: int, pixels: np.ndarray):
    """World-space origins and unit directions through continuous pixel positions (N, 2)."""
    x0, x1, y0, y1 = window(camera, width, height)
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    sx = x0 + pixels[:, 0] / width * (x1 - x0)
    sy = y1 - pixels[:, 1] / height * (y1 - y0)
    m = camera.world_from_camera
    n = len(pixels)
    if camera.projection == "perspective":
        local_dirs = np.stack([sx, sy, -np.ones(n)], axis=1)
        origins = np.broadcast_to(m[:3, 3], (n, 3)).copy()
    else:
        local_dirs = np.broadcast_to([0.0, 0.0, -1.0], (n, 3))
        origins = np.stack([sx, sy, np.zeros(n)], axis=1) @ m[:3, :3].T + m[:3, 3]
    dirs = local_dirs @ m[:3, :3].T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return origins, dirs


def project(camera: Camera, width: int, height: int, points: np.ndarray):
    """Pixel positions (N, 2) of world points, and whether each lies in front of the camera."""
    x0, x1, y0, y1 = window(camera, width, height)
    camera_from_world = np.linalg.inv(camera.world_from_camera)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3) @ camera_from_world[:3, :3].T
    p += camera_from_world[:3, 3]
    in_front = p[:, 2] < 0.0
    if camera.projection == "perspective":
        depth = np.where(in_front, -p[:, 2], np.nan)
        sx, sy = p[:, 0] / depth, p[:, 1] / depth
    else:
        sx, sy = p[:, 0], p[:, 1]
    px = (sx - x0) / (x1 - x0) * width
    py = (y1 - sy) / (y1 - y0) * height
    return np.stack([px, py], axis=1), in_front


def light_pixel(camera: Camera, width: int, height: int, light) -> tuple[tuple[float, float] | None, bool]:
    """A light's projected pixel in a width x height image of `camera` (None: a light without a
    position, a distant or dome light, or one behind the camera), and whether it lies in the frame.
    The one place a ray line's start comes from: the fit (fit/problem.py), `inspect`, `pattern add
    ray` and `pattern list`, and the draw page."""
    if not light.local:
        return None, False
    pixel, in_front = project(camera, width, height, light.position[None])
    if not in_front[0]:
        return None, False
    x, y = (float(c) for c in pixel[0])
    return (x, y), bool(0 <= x <= width and 0 <= y <= height)


def clip_from_world(camera: Camera, width: int, height: int) -> np.ndarray:
    """GL clip matrix whose NDC y runs down the image, so framebuffer row j is image row j."""
    return np.diag([1.0, -1.0, 1.0, 1.0]) @ ndc_from_world(camera, width, height)


def ndc_from_world(camera: Camera, width: int, height: int) -> np.ndarray:
    """The camera's projection (column vectors, homogeneous): the image window to x, y in [-1, 1],
    y up, the clipping range to z in [-1, 1] (OpenEXR's worldToNDC is its transpose)."""
    x0, x1, y0, y1 = window(camera, width, height)
    near, far = camera.clipping_range
    if camera.projection == "perspective":
        l, r, b, t = x0 * near, x1 * near, y0 * near, y1 * near
        proj = np.array([
            [2 * near / (r - l), 0, (r + l) / (r - l), 0],
            [0, 2 * near / (t - b), (t + b) / (t - b), 0],
            [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)],
            [0, 0, -1, 0]])
    else:
        proj = np.array([
            [2 / (x1 - x0), 0, 0, -(x1 + x0) / (x1 - x0)],
            [0, 2 / (y1 - y0), 0, -(y1 + y0) / (y1 - y0)],
            [0, 0, -2 / (far - near), -(far + near) / (far - near)],
            [0, 0, 0, 1]])
    return proj @ np.linalg.inv(camera.world_from_camera)
