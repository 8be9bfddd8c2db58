"""Reference metrics of the quick studies that run in seconds (E3, E6, E7), bounded by what the
physics supports, not by the last bits of one machine.

``tests/data/<study>_quick_metrics.json`` holds each study's ``summary.json`` metrics as measured
under every OpenBLAS kernel of :data:`KERNELS` (the same CPU, other floating-point kernels): every
number as ``[lowest, highest]`` over the kernels, everything else as its one value (it must agree
across kernels, or it is a knife edge that no test may state). A run now is compared leaf by leaf:

- strings, booleans, nulls and integers (statuses, step and event counts): equal;
- floats: inside the bound of the first rule of :data:`RULES` that names them; each rule says why
  its bound is where it is.

After a deliberate change of behaviour, regenerate them with ``python tests/study_reference.py``
(it runs each study once per kernel, about a minute).
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

DATA = Path(__file__).parent / "data"
STUDIES = ("e3_smc", "e6_payload_chattering", "e7_faults")

#: OpenBLAS kernels the references are measured under (None: the CPU's own).
KERNELS = (None, "Haswell", "SandyBridge")

#: (pattern searched in the dotted metric path, kind, parameter, why). ``ceiling``: at most
#: ``parameter`` times the highest measured value; ``band``: within ``parameter`` (relative) of
#: the measured range.
RULES = (
    (r"(final|steady)_\w*(error|offset)", "ceiling", 2.0,
     "the residual of a converged loop on exact features sits at its numerical noise floor, where the "
     "kernels differ by up to 18x (E3's final orientation error 0.0028 deg on one, 0.051 deg on another); "
     "twice the highest value measured fails any loss of convergence, which lands orders of magnitude above"),
    (r"torque_hf_", "band", 0.05,
     "the torque's high-frequency energy integrates the floor's residual motion: 0.5 % apart across kernels; "
     "the first-order sign law it is compared with sits 2.5e4 times above"),
    (r"", "band", 0.01,
     "transients, RMS tracking errors, rates and event times are decided by the dynamics: equal across "
     "kernels to 1e-6 (relative) or better; 1 % fails a gain, a law or a schedule that changed"),
)


def reference_path(study: str) -> Path:
    return DATA / f"{study}_quick_metrics.json"


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def rule_for(path: str) -> tuple[str, float, str]:
    """``(kind, parameter, why)`` of the first rule of :data:`RULES` matching ``path``."""
    for pattern, kind, parameter, why in RULES:
        if re.search(pattern, path):
            return kind, parameter, why
    raise AssertionError("RULES ends with a catch-all")


def _outside(now: float, lo: float, hi: float, path: str) -> str | None:
    kind, p, why = rule_for(path)
    if kind == "ceiling":
        low, high = 0.0, p * hi + 1e-12
    else:
        low, high = lo - p * abs(lo) - 1e-12, hi + p * abs(hi) + 1e-12
    if math.isfinite(now) and low <= now <= high:
        return None
    return f"{path}: {now!r} outside [{low:.6g}, {high:.6g}] (measured {lo:.6g}..{hi:.6g}; {why})"


def differences(now, reference, path: str = "metrics") -> list[str]:
    """Where ``now`` (nested JSON values) leaves ``reference`` (the module's format)."""
    if isinstance(reference, dict) and isinstance(now, dict):
        if set(now) != set(reference):
            return [f"{path}: keys {sorted(set(now) ^ set(reference))}"]
        return [d for k in reference for d in differences(now[k], reference[k], f"{path}.{k}")]
    is_range = isinstance(reference, list) and len(reference) == 2 and all(_is_number(x) for x in reference) \
        and any(isinstance(x, float) for x in reference)
    if is_range and _is_number(now):
        out = _outside(float(now), float(reference[0]), float(reference[1]), path)
        return [out] if out else []
    if isinstance(reference, list) and isinstance(now, list):
        if len(now) != len(reference):
            return [f"{path}: {len(now)} items, reference {len(reference)}"]
        return [d for i, (a, b) in enumerate(zip(now, reference)) for d in differences(a, b, f"{path}[{i}]")]
    return [] if now == reference else [f"{path}: {now!r}, reference {reference!r}"]


def assert_matches_reference(results: Path, study: str) -> None:
    now = json.loads((Path(results) / "summary.json").read_text())["metrics"]
    reference = json.loads(reference_path(study).read_text())
    diff = differences(now, reference)
    assert not diff, f"{study} quick metrics left their bounds (python tests/study_reference.py after a deliberate change):\n" + "\n".join(diff[:20])


def merged(runs: list, path: str = "metrics"):
    """The reference of one metrics tree measured several times: numbers as ``[lowest, highest]``
    (integers only where all runs agree), anything else as the one value all runs share."""
    first = runs[0]
    if isinstance(first, dict):
        if any(set(r) != set(first) for r in runs):
            raise SystemExit(f"{path}: keys differ between kernels")
        return {k: merged([r[k] for r in runs], f"{path}.{k}") for k in first}
    if isinstance(first, list):
        if any(len(r) != len(first) for r in runs):
            raise SystemExit(f"{path}: lengths differ between kernels")
        return [merged([r[i] for r in runs], f"{path}[{i}]") for i in range(len(first))]
    if isinstance(first, float) and all(_is_number(r) for r in runs):
        return [float(min(runs)), float(max(runs))]
    if any(r != first for r in runs):
        raise SystemExit(f"{path}: {runs} differ between kernels: a knife edge no reference may state")
    return first


def _measure(study: str, kernel: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("OPENBLAS_")}
    if kernel:
        env["OPENBLAS_CORETYPE"] = kernel
    code = ("import json, sys, tempfile; from pathlib import Path; from experiments import config_path; "
            "from stereo6d.experiment import load_config, run_experiment; d = Path(tempfile.mkdtemp()) / 'r'; "
            f"run_experiment(load_config(config_path({study!r}), quick=True), d, progress=False); "
            "print(json.dumps(json.loads((d / 'summary.json').read_text())['metrics']))")
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True,
                          cwd=Path(__file__).parents[1])
    return json.loads(done.stdout.strip().splitlines()[-1])


if __name__ == "__main__":
    for study in STUDIES:
        runs = [_measure(study, kernel) for kernel in KERNELS]
        reference_path(study).write_text(json.dumps(merged(runs), indent=1, sort_keys=True) + "\n")
        print(reference_path(study), file=sys.stderr)
