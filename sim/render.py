"""Rendered cameras: the one place where OpenCV cameras become PyBullet matrices, and CPU rendering
(TinyRenderer) of full frames or of pixel-exact regions of interest.

Conventions. PyBullet takes a *view matrix* (world -> OpenGL camera, x right, y up, looking along -z)
and an OpenGL *projection matrix*, both as 16 floats in column-major order. The library's cameras
are OpenCV ones (x right, y down, z forward) with a pixel ``(u, v)`` whose origin is the centre of
the top-left pixel. So

    view = T_gl_w = T_GL_CV @ inv(T_w_c)            (T_GL_CV = diag(1, -1, -1, 1))

and, with TinyRenderer sampling image column ``u`` at window coordinate ``x_win = u + OFFSET_U`` and
image row ``v`` at ``y_win = H - v - OFFSET_V`` (it rasterises bottom-up at integer coordinates and
PyBullet flips the rows), ``x_win = (x_ndc + 1) W / 2``, the projection that reproduces
``u = fx X/Z + cx`` is

    [[2 fx/W, 0,      1 - 2 (cx + OFFSET_U)/W, 0],
     [0,      2 fy/H, 2 (cy + OFFSET_V)/H - 1, 0],
     [0,      0,      -(f + n)/(f - n),            -2 f n/(f - n)],
     [0,      0,      -1,                          0]]

(near ``n`` and far ``f`` clipping planes). A region of interest ``(u0, v0, w, h)`` of the full camera
is the camera with principal point ``(cx - u0, cy - v0)`` and size ``w x h``: the same formula, so its
pixels are exactly those of the full frame (tested).

Supersampling. TinyRenderer samples each pixel once, so a marker's edge moves in whole-pixel steps
and its centroid in steps of ~0.05-0.1 px. A real sensor integrates the light over each pixel's
area: with ``supersampling = s`` a region is rendered at ``s x s`` samples per pixel (the camera of
:func:`supersampled_camera`) and each block averaged (``cv2.INTER_AREA``), giving the camera's own
pixels with anti-aliased edges whose grey levels carry the sub-pixel position (detect them with
``DetectorSettings(centroid="coverage")``). The cost grows with the samples.

Cost of a call, measured (CPU per call on the plant's scene, configurations alternated in one
process): about 7 us, plus 13 ns per sample of the region (its buffers cleared, flipped and
copied), plus 0.12 us per triangle of every shape drawn, wherever it falls (its vertices are
transformed: the low-poly arm's 2,400 triangles cost 0.3 ms a call), plus 100-230 ns per sample
that a drawn triangle covers (rasterised and shaded; more for small triangles). So it is mostly
pixels: over the frames of an E2 trial (one sample) a region cost 1.6 ms, of which the buffers
0.1 ms, the markers 0.9 ms (their boards, a quad behind the spheres, fill most of a region) and the
arm's links left in it 0.6 ms; over E8 runs (2 x 2 samples, a 16 cm target) 9.0 ms: 0.9, 5.3, 2.9.
Hence :func:`render_parts` (only boxes around the spheres, what the detector reads) and leaving out
of each region the shapes that cannot reach it (:meth:`sim.plant.PyBulletPlant.observe`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import pybullet

from stereo6d import se3
from stereo6d.camera import PinholeCamera
from stereo6d.checks import as_transform
from stereo6d.conventions import T_GL_CV
from stereo6d.errors import ConfigError

#: Pixel-grid offsets of TinyRenderer (see the module docstring). Measured: with these values small
#: spheres render centred on the analytic projection of their centres to < 0.05 px (tests/test_sim_render.py).
OFFSET_U = 0.0
OFFSET_V = 1.0

#: Default clipping planes [m].
NEAR_M = 0.05
FAR_M = 10.0


def projection_from_K(camera: PinholeCamera, near: float = NEAR_M, far: float = FAR_M,
                      roi: Roi | None = None) -> list[float]:
    """PyBullet projection matrix (16 floats, column-major) of a pinhole camera (see module docstring).

    Parameters
    ----------
    camera : PinholeCamera
        Intrinsics [px] and image size [px].
    near, far : float, m
        Clipping planes, ``0 < near < far``.
    roi : Roi, optional
        The matrix of this region of the image instead: that of :func:`roi_camera` ``(camera, roi)``.
    """
    if not (0.0 < near < far):
        raise ConfigError(f"projection_from_K: expected 0 < near < far [m], got near={near}, far={far}")
    cx, cy, W, H = camera.cx, camera.cy, camera.width, camera.height
    if roi is not None:
        cx, cy, W, H = cx - roi.u0, cy - roi.v0, roi.width, roi.height
    # plain floats, column by column: a 4 x 4 array costs more than the arithmetic
    return [2.0 * camera.fx / W, 0.0, 0.0, 0.0,
            0.0, 2.0 * camera.fy / H, 0.0, 0.0,
            1.0 - 2.0 * (cx + OFFSET_U) / W, 2.0 * (cy + OFFSET_V) / H - 1.0,
            -(far + near) / (far - near), -1.0,
            0.0, 0.0, -2.0 * far * near / (far - near), 0.0]


def K_from_projection(projection: list[float], width: int, height: int) -> PinholeCamera:
    """Inverse of :func:`projection_from_K`: the pinhole camera (no skew) of a PyBullet projection
    matrix (16 floats, column-major) for an image of ``width x height`` [px]."""
    P = np.asarray(projection, float).reshape(4, 4, order="F")
    if abs(P[3, 2] + 1.0) > 1e-9 or abs(P[0, 1]) > 1e-9:
        raise ConfigError(f"K_from_projection: expected a perspective matrix without skew, got rows {P[[0, 3]].tolist()}")
    fx = P[0, 0] * width / 2.0
    fy = P[1, 1] * height / 2.0
    cx = (1.0 - P[0, 2]) * width / 2.0 - OFFSET_U
    cy = (P[1, 2] + 1.0) * height / 2.0 - OFFSET_V
    return PinholeCamera(fx, fy, cx, cy, width, height)


def view_from_T_w_c(T_w_c: np.ndarray, check: bool = True) -> list[float]:
    """PyBullet view matrix (16 floats, column-major) of an OpenCV camera at pose ``T_w_c`` (4, 4):
    ``T_gl_w = T_GL_CV @ inv(T_w_c)``. ``check=False`` skips validating the pose (~0.25 ms), for
    poses the simulator made."""
    T_w_c = as_transform(T_w_c, "T_w_c") if check else T_w_c
    return (T_GL_CV @ se3.inv(T_w_c)).ravel(order="F").tolist()


def T_w_c_from_view(view: list[float]) -> np.ndarray:
    """Inverse of :func:`view_from_T_w_c`: the OpenCV camera pose ``T_w_c`` (4, 4) of a view matrix."""
    T_gl_w = np.asarray(view, float).reshape(4, 4, order="F")
    return se3.inv(T_GL_CV @ T_gl_w)


@dataclass(frozen=True)
class Roi:
    """A region of interest of a camera image: columns ``u0 .. u0 + width - 1``, rows
    ``v0 .. v0 + height - 1`` [px, integers]."""

    u0: int
    v0: int
    width: int
    height: int

    @property
    def area(self) -> int:
        return self.width * self.height

    def union(self, other: "Roi") -> "Roi":
        u0, v0 = min(self.u0, other.u0), min(self.v0, other.v0)
        u1 = max(self.u0 + self.width, other.u0 + other.width)
        v1 = max(self.v0 + self.height, other.v0 + other.height)
        return Roi(u0, v0, u1 - u0, v1 - v0)


def roi_around(camera: PinholeCamera, uv: np.ndarray, margin_px: float) -> Roi | None:
    """The smallest integer region of ``camera``'s image holding every finite pixel of ``uv`` (N, 2)
    grown by ``margin_px`` [px] and clipped to the image; None when nothing of it is in the image."""
    # plain floats: for a marker's few points several times cheaper than small-array reductions
    points = [(u, v) for u, v in np.asarray(uv, float).tolist() if math.isfinite(u) and math.isfinite(v)]
    if not points:
        return None
    us, vs = [p[0] for p in points], [p[1] for p in points]
    u0 = max(math.floor(min(us) - margin_px), 0)
    v0 = max(math.floor(min(vs) - margin_px), 0)
    u1 = min(math.ceil(max(us) + margin_px) + 1, camera.width)
    v1 = min(math.ceil(max(vs) + margin_px) + 1, camera.height)
    if u1 <= u0 or v1 <= v0:
        return None
    return Roi(u0, v0, u1 - u0, v1 - v0)


def sphere_image_bounds(camera: PinholeCamera, P_c: np.ndarray, radius_m: float) -> np.ndarray:
    """Exact bounds (N, 4) ``(u_lo, u_hi, v_lo, v_hi)`` [px] of the images of spheres of radius
    ``radius_m`` [m] centred at ``P_c`` (N, 3) [m, camera frame]: the image columns of the two planes
    through the optical centre, parallel to the camera's y axis, tangent to a sphere,
    ``u = fx tan(atan2(X, Z) -+ asin(r / hypot(X, Z))) + cx`` (rows likewise with ``Y``, ``fy``,
    ``cy``). A sphere wholly before the near clipping plane (``Z + r <= NEAR_M``) draws nothing
    (``inf, -inf``); one that reaches it (``Z - r <= NEAR_M``) is bounded by nothing
    (``-inf, inf``).

    TinyRenderer draws a sphere as a polyhedron inscribed in it, so its samples lie within these
    bounds (tested)."""
    P_c = np.asarray(P_c, float)
    A, Z = P_c[:, :2], P_c[:, 2:3]
    reach = np.arcsin(np.minimum(radius_m / np.hypot(A, Z), 1.0))
    centre = np.arctan2(A, Z)
    f, c = np.array([camera.fx, camera.fy]), np.array([camera.cx, camera.cy])
    lo, hi = f * np.tan(centre - reach) + c, f * np.tan(centre + reach) + c
    unbounded = (Z[:, 0] - radius_m <= NEAR_M)[:, None] | (np.abs(centre) + reach >= 0.5 * np.pi)
    lo, hi = np.where(unbounded, -np.inf, lo), np.where(unbounded, np.inf, hi)
    hidden = (Z[:, 0] + radius_m <= NEAR_M)[:, None]
    lo, hi = np.where(hidden, np.inf, lo), np.where(hidden, -np.inf, hi)
    return np.column_stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1]])


def box_within(bounds: list[float], margin_px: float, region: Roi) -> Roi | None:
    """The integer region holding the pixels of bounds ``(u_lo, u_hi, v_lo, v_hi)`` [px] (infinite
    ones included) grown by ``margin_px`` [px], clipped to ``region``; None when they do not meet."""
    u_lo, u_hi, v_lo, v_hi = bounds
    if not (u_lo <= u_hi and v_lo <= v_hi):
        return None  # no image
    u_end, v_end = region.u0 + region.width, region.v0 + region.height
    # clamped first: the infinite bounds of a sphere at the near plane
    u0 = max(math.floor(max(u_lo - margin_px, region.u0 - 1.0)), region.u0)
    v0 = max(math.floor(max(v_lo - margin_px, region.v0 - 1.0)), region.v0)
    u1 = min(math.ceil(min(u_hi + margin_px, u_end)) + 1, u_end)
    v1 = min(math.ceil(min(v_hi + margin_px, v_end)) + 1, v_end)
    if u1 <= u0 or v1 <= v0:
        return None
    return Roi(u0, v0, u1 - u0, v1 - v0)


def roi_camera(camera: PinholeCamera, roi: Roi) -> PinholeCamera:
    """The camera whose image is the region ``roi`` of ``camera``'s: principal point shifted by
    ``(-u0, -v0)``, size ``roi.width x roi.height``."""
    return PinholeCamera(camera.fx, camera.fy, camera.cx - roi.u0, camera.cy - roi.v0, roi.width, roi.height)


def supersampled_camera(camera: PinholeCamera, s: int) -> PinholeCamera:
    """The camera with ``s x s`` samples per pixel of ``camera``: sample ``(i, j)`` of pixel ``(u, v)``
    at ``(u + (i + 0.5)/s - 0.5, v + (j + 0.5)/s - 0.5)``, so that the mean of each ``s x s`` block is
    the pixel's mean over its area: focal lengths times ``s``, principal point
    ``(c + 0.5) s - 0.5``, size times ``s``."""
    if not (isinstance(s, int) and s >= 1):
        raise ConfigError(f"supersampling: expected an integer >= 1, got {s!r}")
    return PinholeCamera(camera.fx * s, camera.fy * s, (camera.cx + 0.5) * s - 0.5, (camera.cy + 0.5) * s - 0.5,
                         camera.width * s, camera.height * s)


@dataclass(frozen=True)
class Lighting:
    """TinyRenderer lighting. No specular term and no shadows, so a lit colour keeps its hue and
    saturation (the marker detector segments by hue).

    Attributes
    ----------
    direction_w : (3,) direction towards the light, world frame.
    ambient, diffuse : float, coefficients in [0, 1].
    """

    direction_w: tuple[float, float, float] = (1.0, 0.3, 1.0)
    ambient: float = 0.6
    diffuse: float = 0.5


def render_rgb(client, camera: PinholeCamera, T_w_c: np.ndarray, roi: Roi | None = None, lighting: Lighting = Lighting(),
               supersampling: int = 1) -> np.ndarray:
    """Render an RGB image with TinyRenderer (CPU).

    Parameters
    ----------
    client : pybullet_utils.bullet_client.BulletClient
    camera : PinholeCamera
        The full camera (intrinsics and image size) [px].
    T_w_c : (4, 4)
        Pose of the OpenCV camera frame in the world.
    roi : Roi, optional
        Render only this region of the full image; its pixels equal those of the full frame.
    lighting : Lighting
    supersampling : int
        Samples per pixel side (module docstring).

    Returns
    -------
    (h, w, 3) uint8 RGB (C-contiguous), the full image or the region (row 0 at the top).
    """
    return render_view(client, camera, view_from_T_w_c(T_w_c), roi, lighting, supersampling=supersampling)


def render_view(client, camera: PinholeCamera, view: list[float], roi: Roi | None, lighting: Lighting,
                spans: list[tuple[float, float]] | None = None, supersampling: int = 1) -> np.ndarray:
    """:func:`render_rgb` with the view matrix already made (:func:`view_from_T_w_c`): one matrix
    serves every region of a camera's frame. ``spans``, if given, gets the ``time.perf_counter()``
    interval [s] of the rendering proper (TinyRenderer, the conversion of its buffer and the
    averaging of the samples), not of setting it up. ``supersampling``: samples per pixel side
    (module docstring); the result has the camera's (region's) pixels either way."""
    width, height = (camera.width, camera.height) if roi is None else (roi.width, roi.height)
    if supersampling == 1:
        projection = projection_from_K(camera, roi=roi)
    else:
        camera = supersampled_camera(camera if roi is None else roi_camera(camera, roi), supersampling)
        projection = projection_from_K(camera)
    light = list(lighting.direction_w)
    t0 = time.perf_counter()
    _, _, rgba, _, _ = client.getCameraImage(
        width * supersampling,
        height * supersampling,
        viewMatrix=view,
        projectionMatrix=projection,
        renderer=pybullet.ER_TINY_RENDERER,
        flags=pybullet.ER_NO_SEGMENTATION_MASK,
        shadow=0,
        lightDirection=light,
        lightAmbientCoeff=lighting.ambient,
        lightDiffuseCoeff=lighting.diffuse,
        lightSpecularCoeff=0.0,
    )
    rgb = cv2.cvtColor(np.asarray(rgba, dtype=np.uint8).reshape(height * supersampling, width * supersampling, 4),
                       cv2.COLOR_RGBA2RGB)
    if supersampling > 1:
        rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)  # exact block means
    if spans is not None:
        spans.append((t0, time.perf_counter()))
    return rgb


#: TinyRenderer's background (its cleared colour buffer), RGB.
BACKGROUND_RGB = (255, 255, 255)


def render_parts(client, camera: PinholeCamera, view: list[float], roi: Roi, parts: list[Roi], lighting: Lighting,
                 spans: list[tuple[float, float]] | None = None, supersampling: int = 1,
                 before_render: Callable[[Roi], None] | None = None) -> np.ndarray:
    """The image (h, w, 3) uint8 RGB of region ``roi`` of which only ``parts`` (regions within it) are
    rendered (:func:`render_view`, one call each; overlapping parts are drawn twice, the later
    over the earlier), every other pixel :data:`BACKGROUND_RGB`. ``before_render(part)`` sets the
    scene up for each part before it is rendered; ``spans`` and ``supersampling`` as for
    :func:`render_view`."""
    image = np.full((roi.height, roi.width, 3), BACKGROUND_RGB, np.uint8)
    for part in parts:
        if before_render is not None:
            before_render(part)
        u, v = part.u0 - roi.u0, part.v0 - roi.v0
        image[v:v + part.height, u:u + part.width] = render_view(client, camera, view, part, lighting, spans, supersampling)
    return image
