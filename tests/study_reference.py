"""Pinned metrics of the quick studies that run in seconds (E3, E6, E7): the tests of those studies
compare their ``summary.json`` metrics with ``tests/data/<study>_quick_metrics.json`` to 1e-12 of
each number's scale, so a change meant to keep behaviour (a refactoring, a faster formula) shows
any difference. After a deliberate change of behaviour, regenerate them with

    python tests/study_reference.py
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
from pathlib import Path

DATA = Path(__file__).parent / "data"
STUDIES = ("e3_smc", "e6_payload_chattering", "e7_faults")


def reference_path(study: str) -> Path:
    return DATA / f"{study}_quick_metrics.json"


def differences(now, pinned, path: str = "metrics") -> list[str]:
    """Where ``now`` differs from ``pinned`` (nested JSON values): numbers beyond 1e-12 of their
    scale (``max(1, |pinned|)``), anything else not equal."""
    if isinstance(pinned, dict) and isinstance(now, dict):
        if set(now) != set(pinned):
            return [f"{path}: keys {sorted(set(now) ^ set(pinned))}"]
        return [d for k in pinned for d in differences(now[k], pinned[k], f"{path}.{k}")]
    if isinstance(pinned, list) and isinstance(now, list):
        if len(now) != len(pinned):
            return [f"{path}: {len(now)} items, pinned {len(pinned)}"]
        return [d for i, (a, b) in enumerate(zip(now, pinned)) for d in differences(a, b, f"{path}[{i}]")]
    numbers = (int, float)
    if isinstance(pinned, numbers) and isinstance(now, numbers) and not isinstance(pinned, bool):
        if now == pinned or (math.isnan(pinned) and math.isnan(now)):
            return []
        return [] if abs(now - pinned) <= 1e-12 * max(1.0, abs(pinned)) else [f"{path}: {now!r}, pinned {pinned!r}"]
    return [] if now == pinned else [f"{path}: {now!r}, pinned {pinned!r}"]


def assert_matches_pinned(results: Path, study: str) -> None:
    now = json.loads((Path(results) / "summary.json").read_text())["metrics"]
    pinned = json.loads(reference_path(study).read_text())
    diff = differences(now, pinned)
    assert not diff, f"{study} quick metrics moved (python tests/study_reference.py after a deliberate change):\n" + "\n".join(diff[:20])


if __name__ == "__main__":
    from experiments import config_path
    from stereo6d.experiment import load_config, run_experiment

    with tempfile.TemporaryDirectory() as tmp:
        for study in STUDIES:
            run_experiment(load_config(config_path(study), quick=True), Path(tmp) / study, progress=False)
            metrics = json.loads((Path(tmp) / study / "summary.json").read_text())["metrics"]
            reference_path(study).write_text(json.dumps(metrics, indent=1, sort_keys=True) + "\n")
            print(reference_path(study), file=sys.stderr)
