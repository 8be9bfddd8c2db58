"""The disc board: a printed marker whose four cyclic points are the centres of four black discs, an
ArUco marker between them telling which board it is and where its discs lie.

Why discs. A corner, or a straight side, sampled by a pixel grid it is aligned with moves in whole
steps of the grid: every pixel along a side changes together, so no fit over the side (sub-pixel
corners, line fits, the whole marker fitted by ``cv2.findTransformECC``) averages the steps away,
and a square marker seen square-on, as a marker on a flange often is, shows it worst. A disc's edge
crosses the grid at every phase, and its centroid averages all its pixels, as the simulator's
spheres do. On point-sampled synthetic images of a marker square to the grid, moved within a pixel
(tests/test_disc_marker.py), the square marker fitted whole scatters by 0.18 px, the discs by
0.019 px; turned by 10 deg, 0.013 and 0.027 px.

Geometry, in units of the side ``s`` of the discs' square, in image axes (x right, y down, origin at
the board's centre): discs of radius :data:`DISC_RADIUS` centred at ``(-+1/2, -+1/2)``
(:data:`DISC_CENTRES`, OpenCV's corner order: top-left, top-right, bottom-right, bottom-left), so in
the marker frame of :mod:`stereo6d.fiducial` the points are those of a square marker of side ``s``
(``fiducial_points(s)``) and of the simulator's spheres (1 cm discs 8 cm apart); between them the
ArUco marker's black square of side :data:`ARUCO_SIDE`, turned as the board; everything else white
out to :data:`BOARD_HALF_EXTENT` (a 12 cm board for ``s`` = 8 cm). The ArUco marker's one-cell
white margin clears the discs (by 4 mm at ``s`` = 8 cm with ``DICT_4X4_*``'s 6 cells, more with
more cells), and each disc's window (:data:`WINDOW_RADIUS`) clears the ArUco marker's black square
and the board's edge.

Detection (:func:`disc_centres`): the ArUco marker's corners give the board-to-image homography;
each disc's window (its circle of :data:`WINDOW_RADIUS` on the board, mapped into the image) gives a
coverage-weighted centroid, ``sum(w p) / sum(w)`` over its pixels ``p`` with the weight
``w = clip((white - I) / (white - black), 0, 1)``, the levels being the medians of the disc's middle
(inside half its radius) and of the white ring around it (from 1.25 radii out): the fraction of the
pixel the disc covers in an area-integrating camera, 0 or 1 in a point-sampled image (then the
binary centroid). The image of a disc is not centred on the image of its centre (perspective); the
offset, the centroid of the disc's outline mapped by the homography minus the mapped centre
(:func:`perspective_offset`), is subtracted. The homography is then fitted to the four centres and
the windows and offsets taken again from it (:data:`PASSES` in all).

Visibility policy: the board is reported (four points) only when its ArUco marker is found
(:class:`stereo6d.fiducial.FiducialDetector`: once, its corners inside the image) and every disc is
whole: its window inside the image; the disc's middle and its ring at the print's black and white
(those of the ArUco marker's black border and white margin, within :data:`MAX_LEVEL_ERROR` of
their difference, which is at least :data:`MIN_CONTRAST`); its weighted area and second moments
within :data:`MAX_AREA_ERROR` and :data:`MAX_SHAPE_ERROR` of the mapped disc's, under the
homography of the four centres; and its centre within :data:`MAX_SHIFT` (of the side: inside the
window the ArUco marker puts it in) of where the ArUco marker puts it. An occluder over a disc
changes its levels, area or shape; over the ArUco marker, the marker is not found or puts the discs
elsewhere. Otherwise None: never a guess.

Reference: Heikkila, *Geometric camera calibration using circular control points*, IEEE TPAMI 22
(2000) (the perspective offset of a circle's image centre); Mallon & Whelan, *Which pattern?
Biasing aspects of planar calibration patterns and detection methods*, Pattern Recognition Letters
28 (2007).
"""

from __future__ import annotations

import cv2
import numpy as np

#: Disc radius, of the side.
DISC_RADIUS = 1.0 / 8.0
#: Side of the ArUco marker's black square, of the side.
ARUCO_SIDE = 9.0 / 16.0
#: Half the printed board's side, of the side: the discs' windows fit on it.
BOARD_HALF_EXTENT = 3.0 / 4.0
#: Radius of a disc's window (the pixels its centroid weighs), of the side: 1.5 disc radii.
WINDOW_RADIUS = 1.5 * DISC_RADIUS

#: Disc centres (4, 2) and the ArUco marker's corners (4, 2), in board units (module docstring),
#: OpenCV's order.
_SQUARE = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
DISC_CENTRES = _SQUARE.copy()
ARUCO_CORNERS = ARUCO_SIDE * _SQUARE
DISC_CENTRES.flags.writeable = ARUCO_CORNERS.flags.writeable = False

#: Visibility tests (module docstring): least black-to-white contrast [grey levels], largest error of
#: a disc's black or white level (of the print's contrast), largest relative errors of a disc's
#: weighted area and second moments (Frobenius norm, of their trace), largest distance [of the side]
#: of a centre from where the ArUco marker puts it.
MIN_CONTRAST = 30.0
MAX_LEVEL_ERROR = 0.25
MAX_AREA_ERROR = 0.15
MAX_SHAPE_ERROR = 0.15
# a disc further than this from where the ArUco marker puts it is no longer inside its first window;
# the corners of the ArUco marker, 6 px a cell at 1 m, can be a pixel off, which its homography
# nearly doubles at the discs (measured: 2.7 px at 1.1 m, 36 deg of tilt, a side of 50 px)
MAX_SHIFT = WINDOW_RADIUS - DISC_RADIUS

#: Passes of :func:`disc_centres`: the windows of the ArUco marker's homography, then of the discs'.
PASSES = 3

#: Vertices of the polygons standing for circles.
_OUTLINE = np.stack([np.cos(np.linspace(0.0, 2.0 * np.pi, 256, endpoint=False)),
                     np.sin(np.linspace(0.0, 2.0 * np.pi, 256, endpoint=False))], axis=1)

#: :func:`board_image`: samples per pixel side of the drawing (its area-averaged edges).
_DRAW_SAMPLES = 8


def board_image(aruco_image: np.ndarray, side_px: float) -> np.ndarray:
    """The printable board (n, n) uint8, ``n = round(2 BOARD_HALF_EXTENT side_px)``, for discs
    ``side_px`` [px] apart: white, the four discs (each pixel the fraction of it a disc leaves
    white, from :data:`_DRAW_SAMPLES` squared samples), and ``aruco_image`` (its black square, any
    size; resized to the nearest pixel) at the centre."""
    n = round(2.0 * BOARD_HALF_EXTENT * side_px)
    scale = n / (2.0 * BOARD_HALF_EXTENT)  # px per side
    image = np.full((n, n), 255, np.uint8)
    k = _DRAW_SAMPLES
    for c in DISC_CENTRES:
        centre, radius = (c + BOARD_HALF_EXTENT) * scale, DISC_RADIUS * scale  # pixel edges at integers
        u0, v0 = np.floor(centre - radius).astype(int)
        u1, v1 = np.ceil(centre + radius).astype(int)
        samples = (np.arange(k * u0, k * u1) + 0.5) / k, (np.arange(k * v0, k * v1) + 0.5) / k
        inside = ((samples[0][None, :] - centre[0]) ** 2 + (samples[1][:, None] - centre[1]) ** 2 <= radius**2)
        covered = inside.reshape(v1 - v0, k, u1 - u0, k).mean(axis=(1, 3))
        image[v0:v1, u0:u1] = np.rint(255.0 * (1.0 - covered)).astype(np.uint8)
    a = round(ARUCO_SIDE * scale)
    o = (n - a) // 2
    image[o:o + a, o:o + a] = cv2.resize(aruco_image, (a, a), interpolation=cv2.INTER_NEAREST)
    return image


def disc_centres(grey: np.ndarray, aruco_uv: np.ndarray, cells: int) -> np.ndarray | None:
    """The four disc centres (4, 2) [px, OpenCV's order] of a board in ``grey`` (H, W) uint8 whose
    ArUco marker, ``cells`` cells across (its bits and black border), has its corners at
    ``aruco_uv`` (4, 2) [px] (module docstring); None when a disc is not whole."""
    H = cv2.getPerspectiveTransform(ARUCO_CORNERS.astype(np.float32), np.asarray(aruco_uv, np.float32))
    levels = _print_levels(grey, H, cells)
    # the ArUco marker's corners, inside the discs, fix the homography's perspective part poorly: the
    # discs' shapes are checked against the homography of their own centres only
    uv = _centres(grey, H, levels, check_shape=False)
    if uv is None:
        return None
    side_px = np.linalg.norm(np.diff(_map(H, DISC_CENTRES)[[0, 1, 2, 3, 0]], axis=0), axis=1).mean()
    if np.abs(uv - _map(H, DISC_CENTRES)).max() > MAX_SHIFT * side_px:
        return None
    for _ in range(PASSES - 1):
        uv = _centres(grey, cv2.getPerspectiveTransform(DISC_CENTRES.astype(np.float32), uv.astype(np.float32)), levels)
        if uv is None:
            return None
    return uv


def perspective_offset(H: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Centroid of the image of a disc minus the image of its centre (2,) [px]: the disc of
    ``radius`` at ``centre`` (2,) on a plane mapped to the image by the homography ``H`` (3, 3),
    from its outline's polygon (256 vertices)."""
    return _polygon_moments(_map(H, centre + radius * _OUTLINE))[1] - _map(H, centre[None])[0]


def _print_levels(grey: np.ndarray, H: np.ndarray, cells: int) -> tuple[float, float]:
    """The print's black and white grey levels: the medians along the middle of the ArUco marker's
    black border and of the white cell around it, over the middle half of each side (``H``: board
    to image)."""
    cell = ARUCO_SIDE / cells
    t = np.linspace(-0.5, 0.5, 2 * cells + 1)
    out = []
    for h in (0.5 * (ARUCO_SIDE - cell), 0.5 * (ARUCO_SIDE + cell)):
        along, across = t * h, np.full_like(t, h)
        q = np.concatenate([np.stack([along, -across], 1), np.stack([along, across], 1),
                            np.stack([-across, along], 1), np.stack([across, along], 1)])
        uv = _map(H, q).astype(np.float32)
        out.append(float(np.median(cv2.remap(grey, uv[:, :1], uv[:, 1:], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))))
    return out[0], out[1]


def _centres(grey: np.ndarray, H: np.ndarray, levels: tuple[float, float], check_shape: bool = True) -> np.ndarray | None:
    """The discs' centres (4, 2) [px] measured in the windows that ``H`` (board to image) puts them
    in, or None (module docstring); ``levels``: the print's black and white (:func:`_print_levels`)."""
    H_inv = np.linalg.inv(H)
    out = np.empty((4, 2))
    for i, c in enumerate(DISC_CENTRES):
        window = _map(H, c + WINDOW_RADIUS * _OUTLINE)
        (u0, v0), (u1, v1) = np.floor(window.min(axis=0)).astype(int), np.ceil(window.max(axis=0)).astype(int)
        if u0 < 0 or v0 < 0 or u1 > grey.shape[1] - 1 or v1 > grey.shape[0] - 1:
            return None
        u, v = np.meshgrid(np.arange(u0, u1 + 1, dtype=float), np.arange(v0, v1 + 1, dtype=float))
        d = np.linalg.norm(_map(H_inv, np.stack([u.ravel(), v.ravel()], axis=1)) - c, axis=1).reshape(u.shape)
        I = grey[v0:v1 + 1, u0:u1 + 1].astype(float)
        middle, ring = d <= 0.5 * DISC_RADIUS, (d >= 1.25 * DISC_RADIUS) & (d <= WINDOW_RADIUS)
        if not (middle.any() and ring.any()):
            return None
        black, white = np.median(I[middle]), np.median(I[ring])
        tolerance = MAX_LEVEL_ERROR * (levels[1] - levels[0])
        if not (white - black >= MIN_CONTRAST and abs(black - levels[0]) <= tolerance and abs(white - levels[1]) <= tolerance):
            return None
        w = np.clip((white - I) / (white - black), 0.0, 1.0) * (d <= WINDOW_RADIUS)
        area = w.sum()
        p = np.stack([u.ravel(), v.ravel()], axis=1)
        centroid = w.ravel() @ p / area
        expected_area, disc_centroid, expected_cov = _polygon_moments(_map(H, c + DISC_RADIUS * _OUTLINE))
        if check_shape:
            q = p - centroid
            cov = (w.ravel()[:, None] * q).T @ q / area
            if not (abs(area / expected_area - 1.0) <= MAX_AREA_ERROR
                    and np.linalg.norm(cov - expected_cov) <= MAX_SHAPE_ERROR * np.trace(expected_cov)):
                return None
        out[i] = centroid - (disc_centroid - _map(H, c[None])[0])  # the perspective offset (perspective_offset)
    return out


def _map(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    return cv2.perspectiveTransform(np.asarray(p, float)[None], H)[0]


def _polygon_moments(p: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Area, centroid (2,) and covariance (2, 2) of the region inside a simple polygon (n, 2)
    (Green's theorem over its edges, about its first vertex)."""
    o = p[0]
    x, y = (p - o).T
    xn, yn = np.concatenate([x[1:], x[:1]]), np.concatenate([y[1:], y[:1]])
    cross = x * yn - xn * y
    area = 0.5 * cross.sum()
    mean = np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6.0 * area)
    sxx = (cross * (x * x + x * xn + xn * xn)).sum() / (12.0 * area)
    syy = (cross * (y * y + y * yn + yn * yn)).sum() / (12.0 * area)
    sxy = (cross * (x * yn + 2.0 * x * y + 2.0 * xn * yn + xn * y)).sum() / (24.0 * area)
    cov = np.array([[sxx, sxy], [sxy, syy]]) - np.outer(mean, mean)
    return abs(area), mean + o, cov
