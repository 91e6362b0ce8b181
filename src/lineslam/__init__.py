"""lineslam: feature-based EKF-SLAM for 2D wheeled robots.

The joint state lives in :mod:`lineslam.slam.state`; the math of poses and polar lines in
:mod:`lineslam.geometry`; a whole run is :func:`lineslam.slam.step.run`.
"""

__version__ = "0.1.0"
