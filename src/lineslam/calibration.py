"""Calibrating a scan matcher's covariance against a reference trajectory (core math, no I/O).

A matcher reports an increment u_k (pose k in pose k−1's frame) with a covariance from its
Hessian, Σ_H,k, which is known to be optimistic (Censi 2007: correlated beam errors and the
estimated correspondences are not in it). The calibrated model is

    C_k = s · (n_k / 200)^β · Σ_H,k + diag(σ_xy², σ_xy², σ_θ²),
    σ_xy = a₀ + a₁ d,   σ_θ = b₀ + b₁ |Δθ| + b₂ d          (d = |u_xy|, Δθ = u_θ)

— the Hessian's shape scaled, plus a floor that grows with what the step travelled (the same
form as the odometry's noise, config.MotionConfig). n_k is the match's number of
correspondences: Σ_H shrinks like 1/n, but neighbouring beams' errors are correlated, so the
real error does not (β = 1 undoes it; β is chosen on a grid, the rest fitted, since Σ_w below
is linear in s for a given β).

The reference is not truth. A grid-SLAM result is globally consistent but each pose carries
its own small error ("jitter", independent from pose to pose, Σ_ref = diag(r_xy², r_xy², r_θ²));
against increments that jitter is as large as the matcher's own error (about 1–2 cm and 0.3°
per step on the development buildings), but over many steps it stays the same while the
matcher's error grows. So the fit uses the dead-reckoning error over windows of several
lengths k (non-overlapping windows of k steps), each with covariance

    Σ_w = Σ_m G_m C_m G_mᵀ + J_i Σ_ref J_iᵀ + J_j Σ_ref J_jᵀ

(G_m: Jacobian of the composed window w.r.t. increment m; J_i, J_j: of the reference's relative
pose w.r.t. its end poses), and maximizes the Gaussian likelihood of the window errors
jointly in the matcher's parameters and the reference's jitter. Σ_w is linear in s, in the
products of the floor parameters and in r², so each window's terms are computed once and the
fit only combines fixed 3×3 matrices.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize
from scipy.stats import chi2

from lineslam.arrays import FloatArray, IntArray
from lineslam.geometry import wrap_angle

#: Parameter names of the model, in the order of :meth:`CovarianceModel.vector`.
MODEL_PARAMETERS = (
    "scale",
    "sigma_xy_m",
    "xy_per_m",
    "sigma_theta_rad",
    "theta_per_rad",
    "theta_per_m_rad",
)


@dataclass(frozen=True)
class CovarianceModel:
    """C = scale · Σ_H + diag(σ_xy², σ_xy², σ_θ²) with floors growing with the step."""

    scale: float = 1.0
    sigma_xy_m: float = 0.0
    xy_per_m: float = 0.0
    sigma_theta_rad: float = 0.0
    theta_per_rad: float = 0.0  # rad of σ per rad turned
    theta_per_m_rad: float = 0.0  # rad of σ per metre moved

    def vector(self) -> FloatArray:
        return np.array([getattr(self, name) for name in MODEL_PARAMETERS], dtype=float)

    @classmethod
    def from_vector(cls, v: FloatArray) -> CovarianceModel:
        return cls(**{name: float(x) for name, x in zip(MODEL_PARAMETERS, v, strict=True)})

    def floor_sigmas(self, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(σ_xy, σ_θ) of the floor for increments ``u`` (n, 3)."""
        u = np.asarray(u, dtype=float).reshape(-1, 3)
        d = np.hypot(u[:, 0], u[:, 1])
        turn = np.abs(wrap_angle(u[:, 2]))
        s_xy = self.sigma_xy_m + self.xy_per_m * d
        s_th = self.sigma_theta_rad + self.theta_per_rad * turn + self.theta_per_m_rad * d
        return s_xy, s_th

    def apply(self, hessian_cov: FloatArray, u: FloatArray) -> FloatArray:
        """The calibrated covariances (n, 3, 3) of increments ``u`` (n, 3) whose Hessian
        covariances are ``hessian_cov`` (n, 3, 3)."""
        cov = self.scale * np.asarray(hessian_cov, dtype=float).reshape(-1, 3, 3)
        s_xy, s_th = self.floor_sigmas(u)
        out = cov.copy()
        out[:, 0, 0] += s_xy**2
        out[:, 1, 1] += s_xy**2
        out[:, 2, 2] += s_th**2
        return 0.5 * (out + np.swapaxes(out, 1, 2))


# -- increments and their NEES --------------------------------------------------------------


def relative_poses(poses: FloatArray, start: IntArray, end: IntArray) -> FloatArray:
    """Pose ``end[i]`` in the frame of pose ``start[i]`` (indices into ``poses``), vectorized."""
    a = np.asarray(poses, dtype=float)[start]
    b = np.asarray(poses, dtype=float)[end]
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    return np.column_stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[:, 2] - a[:, 2])])


def increments(poses: FloatArray) -> FloatArray:
    """u_k = pose_{k−1} ⊖ pose_k for k = 1 … n−1."""
    n = len(poses)
    return relative_poses(poses, np.arange(n - 1), np.arange(1, n))


def pose_difference(a: FloatArray, b: FloatArray) -> FloatArray:
    """a − b in coordinates, the angle wrapped (the error convention of Q on increments)."""
    e = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    e[..., 2] = wrap_angle(e[..., 2])
    return e


def nees_values(errors: FloatArray, covariances: FloatArray) -> FloatArray:
    """eᵀ C⁻¹ e for each row (n, d) and covariance (n, d, d)."""
    e = np.asarray(errors, dtype=float)
    sol = np.linalg.solve(np.asarray(covariances, dtype=float), e[..., None])[..., 0]
    return np.einsum("ij,ij->i", e, sol)


def consistency(values: FloatArray, dof: int = 3, confidence: float = 0.99) -> dict[str, float]:
    """Mean and median NEES and the share inside the ``confidence`` χ²(dof) bound (ideal: dof,
    the χ² median, and ``confidence``)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "inside": float("nan"), "n": 0}
    bound = float(chi2.ppf(confidence, dof))
    return {
        "mean": float(np.mean(v)),
        "median": float(np.median(v)),
        "inside": float(np.mean(v <= bound)),
        "n": int(v.size),
    }


# -- windows of dead reckoning --------------------------------------------------------------


def _compound_jacobians(a: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """∂(a⊕b)/∂a and ∂(a⊕b)/∂b for rows of a, b (n, 3)."""
    n = a.shape[0]
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    j1 = np.tile(np.eye(3), (n, 1, 1))
    j1[:, 0, 2] = -s * b[:, 0] - c * b[:, 1]
    j1[:, 1, 2] = c * b[:, 0] - s * b[:, 1]
    j2 = np.zeros((n, 3, 3))
    j2[:, 0, 0], j2[:, 0, 1], j2[:, 1, 0], j2[:, 1, 1], j2[:, 2, 2] = c, -s, s, c, 1.0
    return j1, j2


def _compose_rows(a: FloatArray, b: FloatArray) -> FloatArray:
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.column_stack(
        [
            a[:, 0] + c * b[:, 0] - s * b[:, 1],
            a[:, 1] + s * b[:, 0] + c * b[:, 1],
            wrap_angle(a[:, 2] + b[:, 2]),
        ]
    )


@dataclass
class Windows:
    """Non-overlapping windows of ``k`` increments: their errors and the fixed parts of Σ_w.

    ``hessian``: Σ_m G_m Σ_H,m G_mᵀ; ``floor``: (6 + 6) matrices Σ_m mono_m G_m[:, c] G_m[:, c]ᵀ
    for the monomials of the floor's σ², xy columns then θ column; ``reference``: the jitter
    terms for r_xy² and r_θ²; ``errors``: composed matcher − reference relative pose.
    """

    k: int
    errors: FloatArray
    hessian: FloatArray
    floor_xy: FloatArray  # (w, 3, 3, 3): monomials 1, d, d²
    floor_theta: FloatArray  # (w, 6, 3, 3): monomials 1, t², d², t, d, t·d
    reference_xy: FloatArray
    reference_theta: FloatArray
    weight: float = 1.0
    ok: FloatArray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def covariance(self, model: CovarianceModel, ref_xy: float, ref_theta: float) -> FloatArray:
        a0, a1 = model.sigma_xy_m, model.xy_per_m
        b0, b1, b2 = model.sigma_theta_rad, model.theta_per_rad, model.theta_per_m_rad
        cxy = np.array([a0 * a0, 2 * a0 * a1, a1 * a1])
        cth = np.array([b0 * b0, b1 * b1, b2 * b2, 2 * b0 * b1, 2 * b0 * b2, 2 * b1 * b2])
        return (
            model.scale * self.hessian
            + np.einsum("m,wmij->wij", cxy, self.floor_xy)
            + np.einsum("m,wmij->wij", cth, self.floor_theta)
            + ref_xy**2 * self.reference_xy
            + ref_theta**2 * self.reference_theta
        )


def correspondence_factor(correspondences: FloatArray, exponent: float) -> FloatArray:
    """(n / 200)^β per step (frontend.icp.REFERENCE_CORRESPONDENCES); 1 where n is unknown."""
    n = np.asarray(correspondences, dtype=float)
    if exponent == 0.0:
        return np.ones_like(n)
    return np.where(np.isfinite(n) & (n > 0), (np.maximum(n, 1.0) / 200.0) ** exponent, 1.0)


def make_windows(
    u: FloatArray, hessian_cov: FloatArray, reference: FloatArray, k: int, offset: int = 0
) -> Windows:
    """The windows of ``k`` increments of ``u`` (n, 3) starting at ``offset``, against the
    ``reference`` poses (n + 1, 3; NaN rows drop the windows that touch them)."""
    u = np.asarray(u, dtype=float)
    h = np.asarray(hessian_cov, dtype=float)
    ref = np.asarray(reference, dtype=float)
    starts = np.arange(offset, len(u) - k + 1, k)
    ends = starts + k
    good = np.all(np.isfinite(ref[starts]), axis=1) & np.all(np.isfinite(ref[ends]), axis=1)
    steps = starts[:, None] + np.arange(k)[None, :]  # (w, k)
    good &= np.all(np.isfinite(h[steps]).reshape(len(starts), -1), axis=1)
    starts, ends, steps = starts[good], ends[good], steps[good]
    w = len(starts)
    pose = np.zeros((w, 3))
    gs = np.zeros((w, k, 3, 3))
    for m in range(k):
        step = u[steps[:, m]]
        j1, j2 = _compound_jacobians(pose, step)
        if m:
            gs[:, :m] = np.einsum("wij,wmjk->wmik", j1, gs[:, :m])
        gs[:, m] = j2
        pose = _compose_rows(pose, step)
    ref_rel = relative_poses(ref, starts, ends)
    errors = pose_difference(pose, ref_rel)
    hk = h[steps]  # (w, k, 3, 3)
    hessian = np.einsum("wmij,wmjk,wmlk->wil", gs, hk, gs)
    us = u[steps]
    d = np.hypot(us[..., 0], us[..., 1])
    t = np.abs(wrap_angle(us[..., 2]))
    one = np.ones_like(d)
    outer_xy = np.einsum("wmi,wmj->wmij", gs[..., 0], gs[..., 0]) + np.einsum(
        "wmi,wmj->wmij", gs[..., 1], gs[..., 1]
    )
    outer_th = np.einsum("wmi,wmj->wmij", gs[..., 2], gs[..., 2])
    floor_xy = np.stack([np.einsum("wm,wmij->wij", mono, outer_xy) for mono in (one, d, d * d)], 1)
    floor_theta = np.stack(
        [np.einsum("wm,wmij->wij", mono, outer_th) for mono in (one, t * t, d * d, t, d, t * d)], 1
    )
    # Reference jitter: z = ⊖x_i ⊕ x_j; ∂z/∂x_i = [−R_iᵀ | (t_y, −t_x, −1)], ∂z/∂x_j =
    # [R_iᵀ | (0, 0, 1)]; isotropic x, y jitter makes the rotations drop out.
    tx, ty = ref_rel[:, 0], ref_rel[:, 1]
    lever = np.column_stack([ty, -tx, -np.ones(w)])
    e3 = np.zeros((w, 3))
    e3[:, 2] = 1.0
    reference_xy = np.tile(np.diag([2.0, 2.0, 0.0]), (w, 1, 1))
    reference_theta = np.einsum("wi,wj->wij", lever, lever) + np.einsum("wi,wj->wij", e3, e3)
    return Windows(k, errors, hessian, floor_xy, floor_theta, reference_xy, reference_theta)


# -- the fit ----------------------------------------------------------------------------------

#: Parameters of the fit, in order: the model's, then the reference jitter r_xy (m), r_θ (rad).
FIT_PARAMETERS = (*MODEL_PARAMETERS, "reference_xy_m", "reference_theta_rad")


@dataclass(frozen=True)
class Fit:
    model: CovarianceModel
    reference_xy_m: float
    reference_theta_rad: float
    nll: float


def _nll(windows: list[Windows], v: FloatArray) -> float:
    model = CovarianceModel.from_vector(v[:6])
    total = 0.0
    for win in windows:
        if win.errors.shape[0] == 0:
            continue
        cov = win.covariance(model, v[6], v[7]) + 1e-12 * np.eye(3)
        sign, logdet = np.linalg.slogdet(cov)
        if np.any(sign <= 0):
            return 1e30
        m = nees_values(win.errors, cov)
        total += win.weight * float(np.mean(logdet + m))
    return total


def fit_model(
    windows: list[Windows],
    fixed: dict[str, float] | None = None,
    start: dict[str, float] | None = None,
) -> Fit:
    """Maximum-likelihood model and reference jitter for the window errors (each window set
    weighted by its ``weight``, its windows averaged). ``fixed`` holds parameters at a value
    (e.g. ``{"reference_xy_m": 0, "reference_theta_rad": 0}`` to fit against the reference as
    if it were truth)."""
    fixed = dict(fixed or {})
    init = {
        "scale": 2.0,
        "sigma_xy_m": 0.01,
        "xy_per_m": 0.01,
        "sigma_theta_rad": 0.003,
        "theta_per_rad": 0.01,
        "theta_per_m_rad": 0.001,
        "reference_xy_m": 0.01,
        "reference_theta_rad": 0.003,
    } | dict(start or {})
    free = [name for name in FIT_PARAMETERS if name not in fixed]

    def full(x: FloatArray) -> FloatArray:
        values = dict(fixed)
        # Square roots as the free variables keep every parameter ≥ 0 without bounds.
        values.update({name: float(xi * xi) for name, xi in zip(free, x, strict=True)})
        return np.array([values[name] for name in FIT_PARAMETERS])

    x0 = np.sqrt(np.array([init[name] for name in free]))
    res = minimize(
        lambda x: _nll(windows, full(x)),
        x0,
        method="Nelder-Mead",
        options={"maxiter": 4000, "maxfev": 6000, "xatol": 1e-5, "fatol": 1e-7},
    )
    res = minimize(
        lambda x: _nll(windows, full(x)),
        res.x,
        method="Powell",
        options={"maxiter": 4000, "xtol": 1e-6, "ftol": 1e-9},
    )
    v = full(res.x)
    return Fit(CovarianceModel.from_vector(v[:6]), float(v[6]), float(v[7]), float(res.fun))
