"""README stays true: its tour runs, and CI runs the test command it shows."""

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_tour_runs():
    block = re.search(r"```python\n(.*?)```", README, re.S).group(1)
    namespace: dict = {}
    exec(compile(block, "README tour", "exec"), namespace)
    m = namespace["m"]
    assert m.W_s.shape == (6,) and abs(m.cos_beta) > 0


def test_ci_runs_the_readme_test_command():
    script = ROOT / ".ci" / "run"
    out = subprocess.run(
        ["awk", '/<!-- test-command -->/{f=1; next} f && /^```/{n++; if (n==2) exit; next} f && n==1', str(ROOT / "README.md")],
        capture_output=True, text=True, check=True,
    ).stdout.strip()
    assert "pytest" in out and "pip install" in out
    assert "<!-- test-command -->" in script.read_text()
