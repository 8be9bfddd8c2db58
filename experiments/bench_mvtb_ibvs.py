"""Side-by-side timing of one IBVS iteration in the Machine Vision Toolbox for Python (Corke).

Run it with an interpreter that has ``machinevision-toolbox-python`` installed (kept out of the
project's dependencies, e.g. a separate venv), right before or after ``stereo6d bench ibvs_step_us``
on the same machine::

    /tmp/venv_mvtb/bin/python experiments/bench_mvtb_ibvs.py

It times ``IBVS.step`` (project the points, build the Jacobian with the true depths, pseudo-inverse,
update the camera pose) on Corke's standard example (RVC §15.2.2), the same example and the same
per-iteration work as ``stereo6d.bench.ibvs_step_us``, and prints one JSON object.
"""

import json
import time

import numpy as np
from machinevisiontoolbox import IBVS, CentralCamera, mkgrid
from spatialmath import SE3


def main(n: int = 2000, warmup: int = 20) -> dict:
    camera = CentralCamera.Default(pose=SE3.Trans(1, 1, -3) * SE3.Rz(0.6))
    P = mkgrid(2, side=0.5, pose=SE3.Tz(3))
    pd = 200 * np.array([[-1, -1, 1, 1], [-1, 1, 1, -1]]) + np.c_[camera.pp]
    ibvs = IBVS(camera, P=P, p_d=pd, graphics=False)
    ibvs.init()
    samples = np.empty(n)
    for k in range(warmup + n):
        t0 = time.perf_counter()
        ibvs.step(k)
        if k >= warmup:
            samples[k - warmup] = time.perf_counter() - t0
    return {"mvtb_ibvs_step_us": float(np.median(samples) * 1e6), "n": n}


if __name__ == "__main__":
    print(json.dumps(main()))
