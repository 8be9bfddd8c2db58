"""The bounds of the quick studies' reference metrics (tests/study_reference.py) pass every value
measured across the kernels and fail a real regression: a 2x worse final error beyond the floor, a
slower convergence, a changed status or count."""

from __future__ import annotations

import copy
import json

import pytest

from study_reference import STUDIES, differences, reference_path


def _lowest(ref):
    """A metrics tree at the low end of every measured range."""
    if isinstance(ref, dict):
        return {k: _lowest(v) for k, v in ref.items()}
    if isinstance(ref, list) and len(ref) == 2 and all(isinstance(x, (int, float)) for x in ref) and any(isinstance(x, float) for x in ref):
        return ref[0]
    if isinstance(ref, list):
        return [_lowest(v) for v in ref]
    return ref


@pytest.mark.parametrize("study", STUDIES)
def test_measured_values_pass(study):
    ref = json.loads(reference_path(study).read_text())
    assert differences(_lowest(ref), ref) == []


def test_regressions_fail():
    ref = json.loads(reference_path("e3_smc").read_text())
    ok = _lowest(ref)
    for mutate, what in (
        (lambda m: m["regulation"].update(final_orientation_error_deg=2.1 * ref["regulation"]["final_orientation_error_deg"][1]), "final_orientation"),
        (lambda m: m["regulation"].update(convergence_rate_per_s=0.5 * m["regulation"]["convergence_rate_per_s"]), "convergence_rate"),
        (lambda m: m["tracking"].update(rms_tracking_error_px=2.0 * m["tracking"]["rms_tracking_error_px"]), "rms_tracking"),
        (lambda m: m["regulation"].update(status="diverged"), "status"),
        (lambda m: m["regulation"].update(steps=749), "steps"),
        (lambda m: m["regulation"].update(final_position_error_mm=float("nan")), "final_position"),
    ):
        now = copy.deepcopy(ok)
        mutate(now)
        diff = differences(now, ref)
        assert len(diff) == 1 and what in diff[0], (what, diff)
