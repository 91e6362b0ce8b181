"""Central-difference Jacobians for tests (angles in outputs are wrapped before differencing)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from lineslam.geometry import wrap_angle


def numerical_jacobian(
    f: Callable[[np.ndarray], np.ndarray],
    x: np.ndarray,
    angle_outputs: Sequence[int] = (),
    eps: float = 1e-6,
) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    y0 = np.asarray(f(x), dtype=float)
    jac = np.zeros((y0.size, x.size))
    for k in range(x.size):
        dx = np.zeros_like(x)
        dx[k] = eps
        diff = np.asarray(f(x + dx), dtype=float) - np.asarray(f(x - dx), dtype=float)
        for a in angle_outputs:
            diff[a] = wrap_angle(diff[a])
        jac[:, k] = diff / (2 * eps)
    return jac
