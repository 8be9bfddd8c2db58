"""Printed fiducial markers (ArUco and AprilTag families) through OpenCV's ``cv2.aruco.ArucoDetector``.

A fiducial is one square marker: its four corners, in OpenCV's order (top-left, top-right,
bottom-right, bottom-left of the marker image), are the four cyclic points of method.md §2. The
marker model follows from the side length ``s`` alone (:func:`fiducial_points`): in the marker frame
of OpenCV's ArUco module (x right, y up on the printed face, z out of it towards the viewer) the
corners are ``(-s/2, s/2, 0), (s/2, s/2, 0), (s/2, -s/2, 0), (-s/2, -s/2, 0)``. The visual frame
built from them (a/b vectors of method.md §2) is that frame turned by pi about its y axis
(``e1 = -x``, ``e3 = -z``: into the printed face), which ``visual_orientation(P_marker)`` gives, so
the library's marker-relative quantities (``R_ee_marker``) need no special case.

What is printed (:data:`LAYOUTS`, :attr:`FiducialSpec.layout`): the square marker, whose corners are
the points, or the disc board of :mod:`stereo6d.disc_marker` (``"discs"``), whose four discs'
centres are, the ArUco marker between them naming it and placing its discs. Either way the model is
:func:`fiducial_points` of the points' side; the board's discs are several times less noisy than
the square's corners where the marker's sides run along the pixel grid (:mod:`stereo6d.disc_marker`).

Correspondence is by id: a marker is looked for by its dictionary and id, never by position.
Corners are refined to sub-pixel (``refinement``: ``"subpix"``, OpenCV's ``cornerSubPix`` on the
detected corners; ``"contour"``, line fits to the border; ``"apriltag"``, the AprilTag quad fit;
``"ecc"``, the whole marker fitted, :func:`refine_by_ecc`). A corner rests on the few pixels around
it; ``"ecc"`` fits the homography of the printed marker (its bits and one cell of white margin) to
every pixel of its image by maximising the enhanced correlation coefficient (Evangelidis & Psarakis,
*Parametric image alignment using enhanced correlation coefficient maximization*, IEEE TPAMI 30
(2008); ``cv2.findTransformECC``), started from the sub-pixel corners, and maps the square's corners
through it: on the synthetic images of tests/fiducial_images.py (grey noise of 2 levels) the
corners are off by 0.009 px RMS against 0.20 px with ``"subpix"``, for under 1 ms more per marker.
Where the fit fails or would move a corner by more than :data:`ECC_MAX_SHIFT_PX`, the sub-pixel
corners are kept.

Visibility policy: a marker is reported (all four corners visible, with pixels) only when it is
detected exactly once, every corner lies at least ``border_margin_px`` inside the image, and its
four sides are where the corners say (:func:`edge_offsets`; a disc board instead passes the tests of
:func:`stereo6d.disc_marker.disc_centres`, every disc whole); otherwise all four corners are
reported not visible with NaN pixels. ArUco finds a marker from a closed four-sided contour whose
bits decode to the id (with error correction), so a marker cut by the image edge is not found, but
an occluder over a corner can extend the contour: the quad then snaps to the occluder's corner and
the bits still decode (measured: a grey 13 px square over a corner of a 80 px marker moved that
corner by 8.5 px, its sides' steps 4.5 px off their lines against 0.28 px at most for 100 whole markers). The side test catches it: along each side, away from the corners, the dark-to-
bright step across the side must lie within ``max_edge_offset_px`` of the line through the two
corners (the printed marker needs its white margin, as ArUco's own detection does). Two detections
of the same id are ambiguous. A partial marker never gives a measurement.

Pixel convention: OpenCV's corner coordinates have the origin at the centre of the top-left pixel,
the library's convention (:mod:`stereo6d.camera`).

Reference: Garrido-Jurado et al., *Automatic generation and detection of highly reliable fiducial
markers under occlusion*, Pattern Recognition 47 (2014); Olson, *AprilTag* (ICRA 2011).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from stereo6d.disc_marker import board_image, disc_centres
from stereo6d.errors import ConfigError, ShapeError
from stereo6d.plants import View

#: The predefined dictionaries of ``cv2.aruco`` by name (ArUco ``DICT_4X4_50`` ... and AprilTag
#: ``DICT_APRILTAG_36h11`` ...).
DICTIONARIES: dict[str, int] = {n: getattr(cv2.aruco, n) for n in dir(cv2.aruco) if n.startswith("DICT_")}

#: Corner refinements of :class:`FiducialDetector`: OpenCV's, and ``"ecc"`` (its sub-pixel corners,
#: then :func:`refine_by_ecc`).
REFINEMENTS = {"subpix": cv2.aruco.CORNER_REFINE_SUBPIX, "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
               "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG, "none": cv2.aruco.CORNER_REFINE_NONE,
               "ecc": cv2.aruco.CORNER_REFINE_SUBPIX}

#: :func:`refine_by_ecc`: the template's pixels per cell, the fit's iterations and step tolerance,
#: and the largest corner shift it may make [px].
ECC_PX_PER_CELL = 16
ECC_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-6)
ECC_MAX_SHIFT_PX = 1.5

#: Sub-pixel refinement: iterate until a step is below this [px], at most this many times.
CORNER_MIN_ACCURACY_PX = 1e-3
CORNER_MAX_ITERATIONS = 100

#: What is printed (:class:`FiducialSpec`): ``"square"``, the ArUco marker whose corners are the
#: points; ``"discs"``, the disc board of :mod:`stereo6d.disc_marker` whose discs' centres are.
LAYOUTS = {"aruco": "square", "discs": "discs"}

_SPEC = re.compile(r"^(aruco|discs):([A-Za-z0-9_]+):([0-9]+):(.+)$")


def dictionary_size(name: str) -> int:
    """Number of markers in the predefined dictionary ``name`` (raises :class:`ConfigError` for an
    unknown name)."""
    if name not in DICTIONARIES:
        raise ConfigError(f"marker dictionary: expected one of {sorted(DICTIONARIES)}, got {name!r}")
    return int(cv2.aruco.getPredefinedDictionary(DICTIONARIES[name]).bytesList.shape[0])


def fiducial_points(side_m: float) -> np.ndarray:
    """Corners (4, 3) [m] of a square marker of side ``side_m`` [m] in its marker frame, in OpenCV's
    order (top-left, top-right, bottom-right, bottom-left; module docstring)."""
    if not (isinstance(side_m, (int, float)) and math.isfinite(side_m) and side_m > 0):
        raise ConfigError(f"marker side: expected a positive length [m], got {side_m!r}")
    h = 0.5 * float(side_m)
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True)
class FiducialSpec:
    """One printed marker: dictionary, id, side length and layout.

    Attributes
    ----------
    dictionary : str
        A name of :data:`DICTIONARIES`, e.g. ``"DICT_4X4_50"``.
    marker_id : int
        In ``[0, dictionary_size(dictionary))``.
    side_m : float, m
        Side of the points' square: the black square (``"square"``) or the discs' centres
        (``"discs"``).
    layout : {"square", "discs"}
        A value of :data:`LAYOUTS`.
    """

    dictionary: str
    marker_id: int
    side_m: float
    layout: str = "square"

    def __post_init__(self) -> None:
        n = dictionary_size(self.dictionary)
        if not (isinstance(self.marker_id, int) and 0 <= self.marker_id < n):
            raise ConfigError(f"marker id: expected an integer in [0, {n}) for {self.dictionary}, got {self.marker_id!r}")
        fiducial_points(self.side_m)
        if self.layout not in LAYOUTS.values():
            raise ConfigError(f"marker layout: expected one of {list(LAYOUTS.values())}, got {self.layout!r}")

    @classmethod
    def parse(cls, text: str) -> "FiducialSpec":
        """A spec from ``aruco:<DICTIONARY>:<id>:<side_m>`` (the ArUco marker, ``side_m`` its black
        square's side), e.g. ``aruco:DICT_4X4_50:7:0.08``, or ``discs:<DICTIONARY>:<id>:<side_m>``
        (the disc board, ``side_m`` between the discs' centres), e.g. ``discs:DICT_4X4_50:7:0.08``.

        Raises
        ------
        ConfigError
            Not of that form, an unknown dictionary, an id outside it, a side that is not a positive
            number [m].
        """
        m = _SPEC.match(str(text).strip())
        if m is None:
            raise ConfigError("--marker: expected aruco:<DICTIONARY>:<id>:<side_m> or discs:<DICTIONARY>:<id>:<side_m> "
                              f"(e.g. aruco:DICT_4X4_50:7:0.08), got {text!r}")
        kind, dictionary, marker_id, side = m.groups()
        try:
            side_m = float(side)
        except ValueError:
            raise ConfigError(f"--marker: expected a side length in metres after the id, got {side!r}") from None
        return cls(dictionary, int(marker_id), side_m, LAYOUTS[kind])

    @property
    def P_marker(self) -> np.ndarray:
        """The points (4, 3) [m] in the marker frame (:func:`fiducial_points`: the square's corners or
        the discs' centres)."""
        return fiducial_points(self.side_m)

    def __str__(self) -> str:
        kind = next(k for k, v in LAYOUTS.items() if v == self.layout)
        return f"{kind}:{self.dictionary}:{self.marker_id}:{self.side_m:g}"


class FiducialDetector:
    """Detector of named fiducial markers of one dictionary, set up once, then applied image after
    image; the same interface as :class:`stereo6d.detection.MarkerDetector` (``names``, ``sizes``,
    ``detect(image, offset_uv, names)``).

    Parameters
    ----------
    dictionary : str
        A name of :data:`DICTIONARIES`.
    markers : mapping name -> int
        The ids looked for, by name (e.g. ``{"ee": 7, "target": 11}``).
    refinement : {"subpix", "contour", "apriltag", "none", "ecc"}
        Of the ArUco marker's corners (with ``layout = "discs"``, the seed of the discs' windows).
    layout : {"square", "discs"}
        What is printed (:data:`LAYOUTS`): the points are the ArUco marker's corners, or the
        centres of the discs of its board (:func:`stereo6d.disc_marker.disc_centres`).
    border_margin_px : float, px
        Least distance of every corner from the image border (module docstring).
    max_edge_offset_px : float, px
        Largest distance of a side's step from the line through its corners (module docstring).
    """

    def __init__(self, dictionary: str, markers: Mapping[str, int], *, refinement: str = "subpix", layout: str = "square",
                 border_margin_px: float = 2.0, max_edge_offset_px: float = 1.5):
        n = dictionary_size(dictionary)
        if refinement not in REFINEMENTS:
            raise ConfigError(f"corner refinement: expected one of {list(REFINEMENTS)}, got {refinement!r}")
        if layout not in LAYOUTS.values():
            raise ConfigError(f"marker layout: expected one of {list(LAYOUTS.values())}, got {layout!r}")
        ids = list(markers.values())
        bad = [i for i in ids if not (isinstance(i, (int, np.integer)) and 0 <= i < n)]
        if bad or len(set(ids)) != len(ids):
            raise ConfigError(f"marker ids: expected distinct integers in [0, {n}) for {dictionary}, got {ids}")
        self.dictionary = dictionary
        self.names = list(markers)
        self.ids = {name: int(i) for name, i in markers.items()}
        self.sizes = [4] * len(self.names)
        self.border_margin_px = float(border_margin_px)
        self.max_edge_offset_px = float(max_edge_offset_px)
        d = cv2.aruco.getPredefinedDictionary(DICTIONARIES[dictionary])
        self._cells = int(d.markerSize) + 2  # the bits and a one-cell black border
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = REFINEMENTS[refinement]
        # OpenCV stops refining once a step is below 0.1 px by default: the corner error then is ~0.1 px
        params.cornerRefinementMinAccuracy = CORNER_MIN_ACCURACY_PX
        params.cornerRefinementMaxIterations = CORNER_MAX_ITERATIONS
        self._detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(DICTIONARIES[dictionary]), params)
        self.refinement = refinement
        self.layout = layout
        self._templates = {name: marker_template(dictionary, i) for name, i in self.ids.items()} if refinement == "ecc" else {}

    def detect(self, image: np.ndarray, offset_uv: tuple[int, int] = (0, 0),
               names: Sequence[str] | None = None) -> dict[str, View]:
        """Detect the markers in an image.

        Parameters
        ----------
        image : (H, W, 3) uint8 RGB, or (H, W) uint8 grey
            The image, or a region of a larger image whose top-left pixel is ``offset_uv``.
        offset_uv : (2,) int, px
            Full-image pixel of the region's top-left pixel; added to the corners.
        names : sequence of str, optional
            The markers to look for (default all).

        Returns
        -------
        dict name -> View
            ``uv`` (4, 2) [px] the points (corners or discs' centres) in OpenCV's order in full-image pixels, NaN where not
            visible; ``visible`` (4,) bool, all or none (module docstring).
        """
        grey = _grey(image)
        names = self.names if names is None else list(names)
        unknown = [n for n in names if n not in self.ids]
        if unknown:
            raise ConfigError(f"names: expected markers among {self.names}, got {unknown}")
        corners, ids, _ = self._detector.detectMarkers(grey)
        found: dict[int, list[np.ndarray]] = {}
        for c, i in zip(corners, [] if ids is None else ids.ravel().tolist()):
            found.setdefault(int(i), []).append(c.reshape(4, 2).astype(float))
        h, w = grey.shape
        m = self.border_margin_px
        out = {}
        for name in names:
            hits = found.get(self.ids[name], [])
            uv = hits[0] if len(hits) == 1 else None
            if uv is not None and not (np.all(uv >= m) and np.all(uv[:, 0] <= w - 1 - m) and np.all(uv[:, 1] <= h - 1 - m)):
                uv = None
            # a disc board's points are its discs', with tests of their own (stereo6d.disc_marker)
            if uv is not None and self.layout == "square" and not np.all(np.abs(edge_offsets(grey, uv, self._cells)) <= self.max_edge_offset_px):
                uv = None
            if uv is not None and self.refinement == "ecc":
                uv = refine_by_ecc(grey, uv, self._templates[name])
            if uv is not None and self.layout == "discs":
                uv = disc_centres(grey, uv, self._cells)
            if uv is None:
                out[name] = View(np.full((4, 2), np.nan), np.zeros(4, bool))
                continue
            out[name] = View(uv + np.asarray(offset_uv, float), np.ones(4, bool))
        return out


#: :func:`edge_offsets`: sample positions along each side (fractions of its length; the ends are
#: left out, where the neighbouring side's step crosses the profiles) and across it (in cells).
EDGE_SAMPLES = np.linspace(0.2, 0.8, 7)
EDGE_PROFILE_CELLS = np.linspace(-0.5, 0.5, 21)


def edge_offsets(grey: np.ndarray, uv: np.ndarray, cells: int) -> np.ndarray:
    """Where each side of a detected marker really is: the offset [px] of the dark-to-bright step
    from the line through its two corners, at :data:`EDGE_SAMPLES` along each side, (4, k), positive
    outwards.

    Each profile runs across the side over :data:`EDGE_PROFILE_CELLS` of a cell (the side's length
    over ``cells``); with the marker's black level ``b`` and its margin's white level ``w`` (the 10th
    and 90th percentiles of all profiles), a profile's step lies where its bright fraction
    ``mean(clip((I - b) / (w - b), 0, 1))`` says: ``(0.5 - fraction) * span`` outwards of the line
    for a profile of length ``span`` (exact for a step, also when blurred symmetrically).

    Parameters
    ----------
    grey : (H, W) uint8
    uv : (4, 2) px, corners in OpenCV's order (clockwise in the image).
    cells : int
        Cells across the marker, its black border included.
    """
    uv = np.asarray(uv, float)
    a, b = uv, uv[[1, 2, 3, 0]]
    side = b - a
    length = np.linalg.norm(side, axis=1)
    normal = np.column_stack([side[:, 1], -side[:, 0]]) / length[:, None]  # outwards for a clockwise quad
    cell = length / cells
    p = a[:, None, None, :] + EDGE_SAMPLES[None, :, None, None] * side[:, None, None, :] \
        + (EDGE_PROFILE_CELLS[None, None, :, None] * cell[:, None, None, None]) * normal[:, None, None, :]
    I = cv2.remap(grey.astype(np.float32), p[..., 0].reshape(-1, 1).astype(np.float32),
                  p[..., 1].reshape(-1, 1).astype(np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    I = I.reshape(p.shape[:3])
    black, white = np.percentile(I, [10, 90])
    if not white - black > 0:
        return np.full(p.shape[:2], np.inf)
    fraction = np.clip((I - black) / (white - black), 0.0, 1.0).mean(axis=2)
    span = (EDGE_PROFILE_CELLS[-1] - EDGE_PROFILE_CELLS[0]) * cell
    return (0.5 - fraction) * span[:, None]


def marker_template(dictionary: str, marker_id: int, px_per_cell: int = ECC_PX_PER_CELL) -> tuple[np.ndarray, np.ndarray]:
    """The image :func:`refine_by_ecc` fits: the marker with one cell of white margin, (n, n)
    float32, and its black square's corners (4, 2) [template px, centres at integers] in OpenCV's
    order."""
    cells = int(cv2.aruco.getPredefinedDictionary(DICTIONARIES[dictionary]).markerSize) + 2
    k = int(px_per_cell)
    image = cv2.copyMakeBorder(marker_image(dictionary, marker_id, k * cells), k, k, k, k, cv2.BORDER_CONSTANT, value=255)
    a, b = k - 0.5, k * (cells + 1) - 0.5  # the square spans pixels k .. k (cells + 1) - 1
    return image.astype(np.float32), np.array([[a, a], [b, a], [b, b], [a, b]], np.float32)


def refine_by_ecc(grey: np.ndarray, uv: np.ndarray, template: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Corners (4, 2) [px] of a detected marker refined by fitting its whole image (module
    docstring): the homography from ``template`` (:func:`marker_template`) to ``grey`` (H, W)
    uint8 that maximises their enhanced correlation coefficient (``cv2.findTransformECC``, started
    at the homography of the detected corners ``uv`` (4, 2) [px]), applied to the template's
    corners. Returns ``uv`` unchanged when the fit fails or would move a corner by more than
    :data:`ECC_MAX_SHIFT_PX`."""
    image, corners = template
    warp = cv2.getPerspectiveTransform(corners, np.asarray(uv, np.float32))
    try:
        _, warp = cv2.findTransformECC(image, grey.astype(np.float32), warp.astype(np.float32), cv2.MOTION_HOMOGRAPHY,
                                       ECC_CRITERIA, None, 1)
    except cv2.error:  # the correlation did not converge (too little of the marker in the region)
        return uv
    fitted = cv2.perspectiveTransform(corners[None].astype(float), warp.astype(float))[0]
    if not (np.all(np.isfinite(fitted)) and np.abs(fitted - uv).max() <= ECC_MAX_SHIFT_PX):
        return uv
    return fitted


def _grey(image) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise ShapeError(f"image: expected an (H, W, 3) or (H, W) uint8 array, got {a.shape} {a.dtype}")
    return a if a.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(a), cv2.COLOR_RGB2GRAY)


def marker_image(dictionary: str, marker_id: int, side_px: int, border_bits: int = 1) -> np.ndarray:
    """The printable image (side_px, side_px) uint8 of marker ``marker_id`` of ``dictionary``:
    the black square with its bits, ``border_bits`` cells of black border included, nothing around
    it (add a white margin when printing; the corners are the square's corners)."""
    spec = FiducialSpec(dictionary, int(marker_id), 1.0)
    d = cv2.aruco.getPredefinedDictionary(DICTIONARIES[spec.dictionary])
    return cv2.aruco.generateImageMarker(d, spec.marker_id, int(side_px), borderBits=int(border_bits))


def disc_board_image(dictionary: str, marker_id: int, side_px: float) -> np.ndarray:
    """The printable disc board (n, n) uint8 of marker ``marker_id`` of ``dictionary`` with its discs'
    centres ``side_px`` [px] apart (:func:`stereo6d.disc_marker.board_image`; ``n`` is 1.5 times
    ``side_px``): print it whole, and measure the distance between two neighbouring discs' centres."""
    spec = FiducialSpec(dictionary, int(marker_id), 1.0)
    cells = int(cv2.aruco.getPredefinedDictionary(DICTIONARIES[dictionary]).markerSize) + 2
    return board_image(marker_image(dictionary, spec.marker_id, cells), side_px)  # one pixel per cell, resized
