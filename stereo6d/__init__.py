"""stereo6d: uncalibrated stereo 6D image-based visual servoing of robot manipulators.

The library is pure numpy/scipy/OpenCV/filterpy/pinocchio; the PyBullet simulator lives in the
separate ``sim`` package and is never imported from here.
"""

__version__ = "0.1.0"
