"""Results on disk: atomic writes of JSON, CSV and NumPy traces, line-by-line files of live
measurements, and the provenance of a run."""

from __future__ import annotations

import csv
import datetime
import io
import json
import os
import platform
import subprocess
import sys
import tempfile
from collections.abc import Iterable, Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) atomically (temp file + rename)."""
    _atomic_write_bytes(Path(path), text.encode())


class LineFile:
    """A text file written line by line as results come in, each line flushed when written, so that
    an interrupted run keeps every finished line (the file is its final name from the first line on,
    e.g. for ``tail -f``); the alternative to an atomic write for a run of unknown length.

    Parameters
    ----------
    path : str or Path, or None
        The file; None writes to standard output.
    header : str
        Written before the first line. The file is created only then, so a run refused before its
        first result leaves an existing file untouched.
    """

    def __init__(self, path: str | Path | None, header: str = ""):
        self.path = None if path is None else Path(path)
        self.header = header
        self.lines = 0
        self._f = None

    def write(self, line: str) -> None:
        """Append ``line`` (with its newline) and flush it."""
        if self._f is None:
            if self.path is None:
                self._f = sys.stdout
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._f = open(self.path, "w", encoding="utf-8")  # noqa: SIM115 (held open across writes, closed by close)
            self._f.write(self.header)
        self._f.write(line)
        self._f.flush()
        self.lines += 1

    def close(self, keep: bool = True) -> None:
        """Finish the file (synced to disk), or remove it when not ``keep`` (a refused run)."""
        f, self._f = self._f, None
        if f is None or f is sys.stdout:
            return
        if keep:
            os.fsync(f.fileno())
        f.close()
        if not keep:
            self.path.unlink(missing_ok=True)


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if hasattr(x, "value") and hasattr(x, "name"):  # Enum
        return x.value
    if isinstance(x, (datetime.date, datetime.time)):  # TOML dates and times
        return x.isoformat()
    return x


def write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically (temp file + rename). Non-finite floats become null."""
    _atomic_write_bytes(Path(path), (json.dumps(_jsonable(obj), indent=2) + "\n").encode())


def write_csv(path: Path, rows: Iterable[Mapping[str, Any]], columns: list[str]) -> None:
    """Write rows (mappings) with the given column order as CSV, atomically."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: _jsonable(row.get(k)) for k in columns})
    _atomic_write_bytes(Path(path), buf.getvalue().encode())


def write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """Write arrays to a compressed ``.npz``, atomically."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    _atomic_write_bytes(Path(path), buf.getvalue())


def provenance(seed: int | None = None) -> dict:
    """Git commit, package versions and platform of this run."""
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, cwd=Path(__file__).parent
        ).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        commit = None
    versions = {}
    for pkg in ("stereo6d", "numpy", "scipy", "opencv-python-headless", "pybullet", "filterpy", "pin"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    return {"seed": seed, "git_commit": commit, "packages": versions, "python": platform.python_version(), "platform": platform.platform()}
