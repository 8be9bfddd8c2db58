"""Experiment studies: one TOML config per study in ``experiments/configs/<name>.toml`` and a thin
script each (no maths here: the equations live in :mod:`stereo6d`).

To add a study:

1. write ``experiments/<module>.py`` with ``run(config, out, rng, progress) -> dict`` (``out`` is a
   :class:`stereo6d.experiment.ResultsDir`; save traces with ``out.save_run``; return a summary with a
   ``metrics`` object whose keys are documented in the module docstring);
2. write ``experiments/configs/<name>.toml`` with ``[experiment] name/entry/seed`` and a ``[quick]``
   table of overrides that keeps ``stereo6d reproduce --quick`` under 3 minutes in total on 2 cores;
3. add ``<name>`` to :data:`STUDIES`, and its figure function to :data:`paper_figures.FIGURES`.
"""

from pathlib import Path

#: Studies run by ``stereo6d reproduce``, in order.
STUDIES = ("e1_pi_rotation", "e2_monte_carlo", "e3_smc", "e4_moving_target", "e5_rig_moved", "e6_payload_chattering", "e7_faults")


def config_path(name: str) -> Path:
    """Path of the config of study ``name``."""
    return Path(__file__).parent / "configs" / f"{name}.toml"
