"""franky-sim for the Franka tests (:func:`sim.franka_scene.franky_sim_server`), skipping the test
with the reason where franky, franky-sim or MuJoCo is missing or the server does not come up."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import pytest


@contextmanager
def franky_sim_server() -> Iterator:
    """The server (:class:`sim.franka_scene.FrankySim`) for the block; the test skips when it cannot
    run here."""
    from sim.franka_scene import FrankySimUnavailable
    from sim.franka_scene import franky_sim_server as server

    try:
        context = server()
        running = context.__enter__()
    except FrankySimUnavailable as exc:
        pytest.skip(str(exc))
    try:
        yield running
    finally:
        context.__exit__(None, None, None)
