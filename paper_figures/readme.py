"""The README's results section, regenerated from saved summaries (never typed by hand).

The section lies between ``<!-- results:begin -->`` and ``<!-- results:end -->``; nothing else in
the README is touched. Per study: status, wall time, whether it was the quick mode, its headline
metrics (the summary's ``headline`` list of dotted metric keys, else every scalar metric) and its
PNG figures.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from stereo6d.errors import ConfigError

BEGIN = "<!-- results:begin -->"
END = "<!-- results:end -->"


def flatten(metrics: Mapping, prefix: str = "") -> dict[str, Any]:
    """Nested metrics as ``{"a.b.c": scalar}`` (lists and arrays left out)."""
    out: dict[str, Any] = {}
    for k, v in metrics.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, key + "."))
        elif v is None or isinstance(v, (bool, int, float, str)):
            out[key] = v
    return out


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "—" if v is None else str(v)


def study_section(results_dir: Path, link_base: Path) -> str:
    """Markdown of one study's results; figure links relative to ``link_base``."""
    summary = json.loads((results_dir / "summary.json").read_text())
    flat = flatten(summary.get("metrics", {}))
    keys = summary.get("headline") or list(flat)
    lines = [
        f"### {summary['name']}",
        "",
        f"status **{summary['status']}**, {'quick' if summary.get('quick') else 'full'} mode, "
        f"seed {summary.get('seed')}, {summary.get('wall_time_s', float('nan')):.1f} s",
        "",
        "| metric | value |",
        "|---|---|",
    ]
    # long texts (a study's written finding) read better as paragraphs than as table cells
    texts = [k for k in keys if isinstance(flat.get(k), str) and len(flat[k]) > 80]
    lines += [f"| `{k}` | {_fmt(flat.get(k))} |" for k in keys if k not in texts]
    lines.append("")
    for k in texts:
        lines += [f"`{k}`:", "", f"> {flat[k]}", ""]
    for png in sorted((results_dir / "figures").glob("*.png")):
        rel = Path(os.path.relpath(png, link_base)).as_posix()
        lines.append(f"![{summary['name']}: {png.stem}]({rel})")
    return "\n".join(lines).rstrip() + "\n"


def results_section(results_root: str | Path, studies: Sequence[str], link_base: str | Path) -> str:
    """Markdown for every study in ``studies`` that has a summary under ``results_root``."""
    root = Path(results_root)
    parts = [
        f"Regenerated from the summaries under `{Path(os.path.relpath(root, link_base)).as_posix()}`.",
        "",
    ]
    for name in studies:
        if (root / name / "summary.json").exists():
            parts.append(study_section(root / name, Path(link_base)))
        else:
            parts.append(f"### {name}\n\nno results yet\n")
    return "\n".join(parts)


def update_readme(readme: str | Path, section: str) -> None:
    """Replace the text between the results markers of ``readme`` with ``section``.

    Raises
    ------
    ConfigError
        The markers are missing or out of order (the README is then left unchanged).
    """
    from stereo6d.results import write_text

    path = Path(readme)
    text = path.read_text()
    i, j = text.find(BEGIN), text.find(END)
    if i < 0 or j < i:
        raise ConfigError(f"{path}: expected a '{BEGIN}' line followed by a '{END}' line")
    new = text[: i + len(BEGIN)] + "\n" + section.rstrip() + "\n" + text[j:]
    write_text(path, new)
