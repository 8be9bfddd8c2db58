"""Typed errors raised at the library's public boundary.

Every message names what was expected and what was found, so a researcher can fix the input
without reading the code.
"""


class Stereo6dError(Exception):
    """Base class of every error this package raises on purpose."""


class ShapeError(Stereo6dError, ValueError):
    """An array has the wrong shape, or holds non-finite values."""


class DegenerateGeometryError(Stereo6dError, ValueError):
    """The geometry admits no unique answer: a point behind a camera, zero or negative disparity,
    collinear or coincident marker points, a rank-deficient matrix, an Euler singularity."""


class ConfigError(Stereo6dError, ValueError):
    """A configuration or trial file is malformed. The message names the key, what was expected
    and what was found."""
