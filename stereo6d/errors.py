"""Typed errors raised at the library's public boundary.

Every message names what was expected and what was found, so a researcher can fix the input
without reading the code.
"""


#: Longest message of a :class:`Stereo6dError`; longer ones keep their head (the key, what was
#: expected) and their tail, a found value thousands of characters long is elided in between.
MAX_MESSAGE = 600


class Stereo6dError(Exception):
    """Base class of every error this package raises on purpose. Its message is one line of at most
    :data:`MAX_MESSAGE` characters, however long or multi-line the value it quotes."""

    def __init__(self, message: object = "", *args: object) -> None:
        text = str(message).replace("\r", "\\r").replace("\n", "\\n")
        if len(text) > MAX_MESSAGE:
            half = (MAX_MESSAGE - 5) // 2
            text = text[:half] + " ... " + text[-half:]
        super().__init__(text, *args)


class ShapeError(Stereo6dError, ValueError):
    """An array has the wrong shape, or holds non-finite values."""


class DegenerateGeometryError(Stereo6dError, ValueError):
    """The geometry admits no unique answer: a point behind a camera, zero or negative disparity,
    collinear or coincident marker points, a rank-deficient matrix, an Euler singularity."""


class ConfigError(Stereo6dError, ValueError):
    """A configuration or trial file is malformed. The message names the key, what was expected
    and what was found."""


class MethodError(Stereo6dError):
    """A controller method's own code failed on a trial: its factory or its ``step`` raised, or it
    broke the controller contract (:class:`ContractError`). The message names the method, the case
    and what went wrong; ``detail`` (str or None) keeps the original traceback text when the failure
    happened in another process."""

    detail: str | None = None


class ContractError(MethodError):
    """A controller broke the step contract of :class:`stereo6d.runner.Controller`: ``step`` cannot
    take ``(state, obs, joints, t, dt)``, or returned something other than a ``ControlOutput`` whose
    ``command`` is 6 numbers and whose ``log`` is a mapping of numbers, with a ``cond`` that is not
    NaN and a boolean ``saturated`` where given (the message names the key)."""
