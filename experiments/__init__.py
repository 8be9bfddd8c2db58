"""Experiment studies: one TOML config per study in ``experiments/configs/<name>.toml``, each naming
its entry function (see :mod:`stereo6d.experiment`)."""

from pathlib import Path

#: Studies run by ``stereo6d reproduce``, in order.
STUDIES = ("e1_pi_rotation",)


def config_path(name: str) -> Path:
    """Path of the config of study ``name``."""
    return Path(__file__).parent / "configs" / f"{name}.toml"
