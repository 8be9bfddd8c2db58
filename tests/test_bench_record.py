"""The speed record's command line (the record itself is a measurement: docs/results/full/bench_monte_carlo)."""

from __future__ import annotations

import importlib.util
import sys

import pytest

from experiments import bench_record


def test_bad_arguments_are_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        bench_record.main(["--out", str(tmp_path), "--rounds", "0"])
    assert exc.value.code == 2 and "--rounds" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


@pytest.mark.skipif(importlib.util.find_spec("machinevisiontoolbox") is not None,
                    reason="this interpreter has the Machine Vision Toolbox: the peer would be timed for real")
def test_an_interpreter_without_the_toolbox_is_a_clear_error():
    # this interpreter has no machinevisiontoolbox: the peer's script fails, and the record says so
    with pytest.raises(SystemExit, match="bench_mvtb_ibvs.py failed: .*machinevisiontoolbox"):
        bench_record._mvtb_step_us(sys.executable)
