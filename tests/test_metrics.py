"""Tests of stereo6d.metrics."""

import numpy as np

from stereo6d.metrics import time_to_converge


def test_time_to_converge():
    t = np.arange(6.0)
    err = np.array([5.0, np.nan, 0.1, 2.0, 0.1, 0.1])
    assert time_to_converge(t, err, 1.0, 0.5) == 3.0  # below for good from t = 4
    assert time_to_converge(t, err, 4.5, 0.5) == 0.0
    assert time_to_converge(t, np.append(err[:-1], 1.0), 0.0, 0.5) is None
