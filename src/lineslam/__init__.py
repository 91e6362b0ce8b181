"""lineslam: feature-based EKF-SLAM for 2D wheeled robots.

The joint state lives in :mod:`lineslam.slam.state`; the math of poses and polar lines in
:mod:`lineslam.geometry`; the filter, one file per step, in :mod:`lineslam.slam`; a whole run is
:func:`lineslam.jobs.runner.run` (also :func:`lineslam.pipeline.run`).
"""

__version__ = "0.1.0"
