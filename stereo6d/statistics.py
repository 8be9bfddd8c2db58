"""Statistics of success rates: the Wilson score interval.

A rate from ``n`` trials is stated with its 95 % interval. The Wilson score interval (Wilson 1927;
Brown, Cai & DasGupta, Statistical Science 16(2), 2001, recommend it over the normal approximation,
which collapses to a point at 0 % and 100 %)::

    centre = (k + z^2/2) / (n + z^2),   half = z sqrt(k (n - k) / n + z^2/4) / (n + z^2)
"""

from __future__ import annotations

import math

from stereo6d.errors import ConfigError

#: The normal quantile of a two-sided 95 % interval.
Z_95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """The Wilson score interval ``(low, high)`` (fractions in [0, 1]) of ``successes`` out of ``n``
    trials; ``(0.0, 1.0)`` for ``n = 0`` (no information)."""
    if not (isinstance(successes, int) and isinstance(n, int) and 0 <= successes <= n):
        raise ConfigError(f"wilson_interval: expected integers 0 <= successes <= n, got {successes!r} of {n!r}")
    if n == 0:
        return 0.0, 1.0
    z2 = z * z
    centre = (successes + z2 / 2.0) / (n + z2)
    half = z * math.sqrt(successes * (n - successes) / n + z2 / 4.0) / (n + z2)
    return max(0.0, centre - half), min(1.0, centre + half)


__all__ = ["Z_95", "wilson_interval"]
