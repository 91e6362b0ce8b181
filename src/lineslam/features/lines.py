"""Polar-line landmarks (ρ, φ) in the world frame, observed as (ρ, φ) in the robot frame."""

from __future__ import annotations

import numpy as np

from lineslam.features.base import FeatureKind, FloatArray
from lineslam.geometry import normalize_line, transform_line, wrap_angle, wrap_scalar


class LineModel:
    """h(x_r, f) = tfPolarLine(⊖x_r, f) and g(x_r, z) = tfPolarLine(x_r, z)."""

    kind = FeatureKind.LINE

    def predict(
        self, pose: FloatArray, features: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        x, y, theta = pose
        lines = np.asarray(features, dtype=float).reshape(-1, 2)
        n = lines.shape[0]
        c, s = np.cos(lines[:, 1]), np.sin(lines[:, 1])
        # Signed ρ (no flip): the observation is aligned to this convention instead, which keeps
        # h smooth where the robot crosses the line's extension (ρ passes through 0).
        pred = np.empty((n, 2))
        pred[:, 0] = lines[:, 0] - x * c - y * s
        pred[:, 1] = wrap_angle(lines[:, 1] - theta)
        h_r = np.zeros((n, 2, 3))
        h_r[:, 0, 0] = -c
        h_r[:, 0, 1] = -s
        h_r[:, 1, 2] = -1.0
        h_f = np.zeros((n, 2, 2))
        h_f[:, 0, 0] = 1.0
        h_f[:, 0, 1] = x * s - y * c
        h_f[:, 1, 1] = 1.0
        return pred, h_r, h_f

    def innovations(
        self, z: FloatArray, r: FloatArray, predicted: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        dphi = wrap_angle(z[:, None, 1] - predicted[None, :, 1])  # (m, n)
        flip = np.abs(dphi) > np.pi / 2
        sign = np.where(flip, -1.0, 1.0)
        v = np.empty((*dphi.shape, 2))
        v[..., 0] = sign * z[:, None, 0] - predicted[None, :, 0]
        v[..., 1] = wrap_angle(np.where(flip, dphi - np.pi, dphi))
        # (−ρ, φ+π) has Jacobian D = diag(−1, 1): only the ρ–φ cross terms change sign.
        r_aligned = np.repeat(r[:, None], dphi.shape[1], axis=1)  # (m, n, 2, 2), one copy
        r_aligned[..., 0, 1] *= sign
        r_aligned[..., 1, 0] *= sign
        return v, r_aligned

    def initialize(
        self, pose: FloatArray, z: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        return transform_line(pose, z)

    def normalize(self, feature: FloatArray) -> tuple[FloatArray, FloatArray]:
        if feature[0] < 0.0:
            return normalize_line(feature), np.diag([-1.0, 1.0])
        return np.array([feature[0], wrap_scalar(float(feature[1]))]), np.eye(2)

    def canonical(self, features: FloatArray) -> tuple[FloatArray, np.ndarray]:
        out = np.array(features, dtype=float).reshape(-1, 2)
        flip = out[:, 0] < 0.0
        out[flip, 0] *= -1.0
        out[flip, 1] += np.pi
        out[:, 1] = wrap_angle(out[:, 1])
        negate = np.zeros(out.shape, dtype=bool)
        negate[:, 0] = flip
        return out, negate

    def canonicalize(self, features: FloatArray) -> np.ndarray | None:
        # Without a ρ < 0, canonical only wraps φ (the identity where φ is already wrapped).
        if not (features[:, 0] < 0.0).any():
            features[:, 1] = wrap_angle(features[:, 1])
            return None
        features[:], negate = self.canonical(features)
        return negate

    def off_canonical(self, features: FloatArray) -> np.ndarray:
        # wrap_angle is not the identity on every in-range φ (e.g. tiny |φ|), so compare with
        # it rather than with the bounds: rows left out stay exactly what canonical gives.
        phi = features[:, 1]
        return np.asarray((features[:, 0] < 0.0) | (wrap_angle(phi) != phi))


LINE_MODEL = LineModel()
