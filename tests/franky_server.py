"""``franky-sim -s mujoco`` in a subprocess for the Franka tests: a fresh server on a free loopback
address (the server picks the first free 127.x.y.z and prints it), stopped with its whole process
group however the test ends. Tests skip, with the reason, where franky or franky-sim is missing or
the server does not come up."""

from __future__ import annotations

import importlib.util
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

#: How long the server may take to print its address (MuJoCo's import and model load: ~3-6 s here).
START_TIMEOUT_S = 60.0


@contextmanager
def franky_sim_server() -> Iterator[str]:
    """Start the server, yield its address, then stop it (SIGINT, then SIGKILL of its process group)."""
    for module in ("franky", "franky_sim", "mujoco"):
        if importlib.util.find_spec(module) is None:
            pytest.skip(f"{module} is not installed (pip install -e \".[franka]\")")
    proc = subprocess.Popen([sys.executable, "-u", "-m", "franky_sim.run_server", "-s", "mujoco"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: list[str] = []
    found = threading.Event()

    def read() -> None:
        for line in proc.stdout:
            lines.append(line)
            if "Connect to the server using" in line:
                found.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        t_end = time.monotonic() + START_TIMEOUT_S
        while not found.wait(0.1):
            if proc.poll() is not None or time.monotonic() > t_end:
                tail = " | ".join(x.strip() for x in lines[-5:])
                pytest.skip(f"franky-sim did not start (exit {proc.poll()}): {tail}")
        address = re.search(r"using '([^']+)'", "".join(lines)).group(1)
        yield address
    finally:
        for sig, wait_s in ((signal.SIGINT, 5.0), (signal.SIGKILL, 5.0)):
            if proc.poll() is not None:
                break
            try:
                os.killpg(proc.pid, sig)
                proc.wait(wait_s)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                pass
        reader.join(1.0)
