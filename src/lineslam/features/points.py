"""Point landmarks (x, y) in the world frame, observed as (range, bearing) in the robot frame.

    h(x_r, f) = [√(Δx² + Δy²), atan2(Δy, Δx) − θ],   (Δx, Δy) = f − (x, y)
    g(x_r, z) = (x, y) + r·(cos(θ + b), sin(θ + b))

Unlike lines, a point has one representation: ``normalize`` and ``canonical`` are identities and
the innovation only wraps the bearing. h is singular at r = 0 (the robot on the landmark); no
sensor reports that, and ``predict`` clamps the range away from zero so H stays finite.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from lineslam.features.base import FeatureKind, FloatArray
from lineslam.geometry import wrap_angle

#: Smallest range used in the Jacobians (m): keeps H finite if a robot drives over a landmark.
MIN_RANGE_M = 1e-6


class PointModel:
    """Range-bearing observation of (x, y) landmarks, vectorized over features."""

    kind = FeatureKind.POINT

    def predict(
        self, pose: FloatArray, features: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        x, y, theta = (float(v) for v in pose)
        pts = np.asarray(features, dtype=float).reshape(-1, 2)
        n = pts.shape[0]
        dx = pts[:, 0] - x
        dy = pts[:, 1] - y
        q = np.maximum(dx * dx + dy * dy, MIN_RANGE_M**2)
        r = np.sqrt(q)
        pred = np.empty((n, 2))
        pred[:, 0] = r
        pred[:, 1] = wrap_angle(np.arctan2(dy, dx) - theta)
        # ∂r/∂f = (Δx, Δy)/r, ∂b/∂f = (−Δy, Δx)/q; the robot position enters with the opposite
        # sign, and ∂b/∂θ = −1.
        h_f = np.empty((n, 2, 2))
        h_f[:, 0, 0] = dx / r
        h_f[:, 0, 1] = dy / r
        h_f[:, 1, 0] = -dy / q
        h_f[:, 1, 1] = dx / q
        h_r = np.zeros((n, 2, 3))
        h_r[:, :, :2] = -h_f
        h_r[:, 1, 2] = -1.0
        return pred, h_r, h_f

    def innovations(
        self, z: FloatArray, r: FloatArray, predicted: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        pred = np.asarray(predicted, dtype=float).reshape(-1, 2)
        v = z[:, None, :] - pred[None, :, :]  # (m, n, 2)
        v[..., 1] = wrap_angle(v[..., 1])
        # (m, n, 2, 2): one copy of each R_i per feature
        r_aligned = np.repeat(np.asarray(r, dtype=float)[:, None], v.shape[1], axis=1)
        return v, r_aligned

    def initialize(
        self, pose: FloatArray, z: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        x, y, theta = (float(v) for v in pose)
        rng, bearing = float(z[0]), float(z[1])
        a = theta + bearing
        c, s = np.cos(a), np.sin(a)
        f = np.array([x + rng * c, y + rng * s])
        g_r = np.array([[1.0, 0.0, -rng * s], [0.0, 1.0, rng * c]])
        g_z = np.array([[c, -rng * s], [s, rng * c]])
        return f, g_r, g_z

    def normalize(self, feature: FloatArray) -> tuple[FloatArray, FloatArray]:
        return np.array(feature, dtype=float).reshape(2), np.eye(2)

    def canonical(self, features: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
        out = np.array(features, dtype=float).reshape(-1, 2)
        return out, np.zeros(out.shape, dtype=bool)

    def off_canonical(self, features: FloatArray) -> NDArray[np.bool_]:
        return np.zeros(features.shape[0], dtype=bool)

    def canonicalize(self, features: FloatArray) -> NDArray[np.bool_] | None:
        return None


POINT_MODEL = PointModel()
