"""Calibrating the line observation noise against a reference trajectory (core math, no I/O).

The filter gives each observed line (ρ, φ) the covariance

    R = C_fit(σ_r) + diag(σ_ρ², σ_φ²)

— the extractor's weighted least-squares covariance (``extraction.range_sigma_m`` per beam,
shrinking like 1/n) plus a constant wall model error (``association.line_sigma_rho_m`` /
``line_sigma_phi_deg``). To check it on real logs without a filter in the way, two scans A and
B taken near each other are placed at their reference poses, the lines of B are carried into
A's frame (z_B → world → A) and compared with the line of A on the same wall:

    v = z_A − h(x_A, g(x_B, z_B)),
    S = R_A + J_B R_B J_Bᵀ + Σ_{x_A} + Σ_{x_B}

with J_B = ∂h/∂L · ∂g/∂z_B and the reference's own per-pose error ("jitter", Σ_ref =
diag(r_xy², r_xy², r_θ²), independent from pose to pose) carried through the pose Jacobians.
Everything in S is linear in a = (σ_r / σ_r,0)² (approximately: the bearing term of the
per-beam variance does not scale), σ_ρ², σ_φ², r_xy² and r_θ², so each pair stores five 2×2
matrices and a fit only combines them. Only unambiguous pairs are used (one candidate each way
inside a gate twice the one used), and the fit's likelihood is a mixture of the Gaussian and a
uniform density over the gate, so the few wrong pairs that pass do not inflate the noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize
from scipy.stats import chi2

from lineslam.arrays import FloatArray
from lineslam.geometry import observe_line, transform_line, wrap_angle

#: The per-pair covariance terms, in the order of :attr:`Pairs.terms`' second axis.
TERMS = ("fit", "wall_rho", "wall_phi", "ref_xy", "ref_theta")


@dataclass(frozen=True)
class NoiseModel:
    """R = fit_scale · C_fit + diag(σ_ρ², σ_φ²); the reference's jitter r_xy, r_θ."""

    fit_scale: float = 1.0
    sigma_rho_m: float = 0.0
    sigma_phi_rad: float = 0.0
    ref_xy_m: float = 0.0
    ref_theta_rad: float = 0.0

    def weights(self) -> FloatArray:
        return np.array(
            [
                self.fit_scale,
                self.sigma_rho_m**2,
                self.sigma_phi_rad**2,
                self.ref_xy_m**2,
                self.ref_theta_rad**2,
            ]
        )

    def baked(self) -> NoiseModel:
        """This model for pairs whose jitter was baked in (:meth:`Pairs.with_reference`)."""
        return NoiseModel(self.fit_scale, self.sigma_rho_m, self.sigma_phi_rad, 1.0, 1.0)

    def range_sigma_m(self, fitted_at_m: float) -> float:
        """The ``extraction.range_sigma_m`` that scales C_fit by ``fit_scale`` (to first order)."""
        return fitted_at_m * float(np.sqrt(self.fit_scale))


@dataclass(frozen=True)
class Pairs:
    """Innovations of matched line pairs and their covariance terms.

    ``v`` (n, 2); ``terms`` (n, 5, 2, 2) in the order of :data:`TERMS`; ``length_m``,
    ``range_m``, ``points`` (n,): the shorter segment's length, the farther segment's distance
    from its robot, the smaller point count of the pair.
    """

    v: FloatArray
    terms: FloatArray
    length_m: FloatArray
    range_m: FloatArray
    points: FloatArray

    @staticmethod
    def empty() -> Pairs:
        z = np.zeros(0)
        return Pairs(np.zeros((0, 2)), np.zeros((0, 5, 2, 2)), z, z, z)

    @staticmethod
    def concat(parts: list[Pairs]) -> Pairs:
        if not parts:
            return Pairs.empty()
        return Pairs(
            np.concatenate([p.v for p in parts]),
            np.concatenate([p.terms for p in parts]),
            np.concatenate([p.length_m for p in parts]),
            np.concatenate([p.range_m for p in parts]),
            np.concatenate([p.points for p in parts]),
        )

    def __len__(self) -> int:
        return int(self.v.shape[0])

    def with_reference(self, ref_xy_m: float, ref_theta_rad: float) -> Pairs:
        """These pairs with their reference's jitter baked into the ref terms: evaluate them
        with ``ref_xy_m = ref_theta_rad = 1`` (:data:`BAKED`), so pairs of buildings whose
        references differ can be pooled in one fit."""
        terms = self.terms.copy()
        terms[:, 3] *= ref_xy_m**2
        terms[:, 4] *= ref_theta_rad**2
        return Pairs(self.v, terms, self.length_m, self.range_m, self.points)

    def covariances(self, model: NoiseModel) -> FloatArray:
        return np.einsum("t,ntij->nij", model.weights(), self.terms)

    def nis(self, model: NoiseModel) -> FloatArray:
        s = self.covariances(model)
        sol = np.linalg.solve(s, self.v[..., None])[..., 0]
        return np.einsum("ij,ij->i", self.v, sol)


def _compose(pose: FloatArray, point: FloatArray) -> FloatArray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.array([pose[0] + c * point[0] - s * point[1], pose[1] + s * point[0] + c * point[1]])


def _to_frame(pose: FloatArray, point: FloatArray) -> FloatArray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = point - pose[:2]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])


def _overlap(line: FloatArray, ends_a: FloatArray, ends_b: FloatArray) -> float:
    """Overlap (m) of two segments projected on ``line``'s direction (negative: a gap)."""
    t = np.array([-np.sin(line[1]), np.cos(line[1])])
    a, b = np.sort(ends_a @ t), np.sort(ends_b @ t)
    return float(min(a[1], b[1]) - max(a[0], b[0]))


@dataclass(frozen=True)
class Gate:
    """A pair is a candidate if |v_ρ| < rho_m, |v_φ| < phi_rad and the segments overlap by
    ≥ overlap_m; it is kept only if no other candidate exists either way inside ``ambiguity``×
    the gate."""

    rho_m: float = 0.15
    phi_rad: float = float(np.deg2rad(3.0))
    overlap_m: float = 0.2
    ambiguity: float = 2.0

    @property
    def uniform_density(self) -> float:
        return 1.0 / (4.0 * self.rho_m * self.phi_rad)


@dataclass(frozen=True)
class ScanLines:
    """One scan's lines in its base frame: (k, 2) lines, (k, 2, 2) fit covariances, (k, 2, 2)
    end points, (k,) point counts, and the scan's reference pose."""

    pose: FloatArray
    lines: FloatArray
    covariances: FloatArray
    endpoints: FloatArray
    points: FloatArray


def _pair_terms(a: ScanLines, b: ScanLines, i: int, j: int) -> tuple[FloatArray, FloatArray]:
    """Innovation of A's line i against B's line j carried into A, and its five terms."""
    world, f1, f2 = transform_line(b.pose, b.lines[j])
    pred, h_r, h_f = observe_line(a.pose, world)
    z = a.lines[i].copy()
    d = np.eye(2)
    if abs(float(wrap_angle(z[1] - pred[1]))) > np.pi / 2:
        z = np.array([-z[0], z[1] + np.pi])
        d[0, 0] = -1.0
    v = np.array([z[0] - pred[0], float(wrap_angle(z[1] - pred[1]))])
    j_b = h_f @ f2
    j_xb = h_f @ f1
    e_rho = np.diag([1.0, 0.0])
    e_phi = np.diag([0.0, 1.0])
    p_xy = np.diag([1.0, 1.0, 0.0])
    p_th = np.diag([0.0, 0.0, 1.0])
    terms = np.stack(
        [
            d @ a.covariances[i] @ d + j_b @ b.covariances[j] @ j_b.T,
            e_rho + j_b @ e_rho @ j_b.T,
            e_phi + j_b @ e_phi @ j_b.T,
            h_r @ p_xy @ h_r.T + j_xb @ p_xy @ j_xb.T,
            h_r @ p_th @ h_r.T + j_xb @ p_th @ j_xb.T,
        ]
    )
    return v, terms


def _candidates(a: ScanLines, b: ScanLines, gate: Gate, widen: float) -> np.ndarray:
    """(k_a, k_b) bool: pairs inside ``widen``× the gate whose segments overlap."""
    out = np.zeros((a.lines.shape[0], b.lines.shape[0]), dtype=bool)
    for j in range(b.lines.shape[0]):
        world, _, _ = transform_line(b.pose, b.lines[j])
        pred, _, _ = observe_line(a.pose, world)
        ends = np.array([_to_frame(a.pose, _compose(b.pose, e)) for e in b.endpoints[j]])
        for i in range(a.lines.shape[0]):
            dphi = float(wrap_angle(a.lines[i, 1] - pred[1]))
            sign = 1.0
            if abs(dphi) > np.pi / 2:
                dphi, sign = float(wrap_angle(dphi - np.pi)), -1.0
            if abs(dphi) >= widen * gate.phi_rad:
                continue
            if abs(sign * a.lines[i, 0] - pred[0]) >= widen * gate.rho_m:
                continue
            out[i, j] = _overlap(pred, a.endpoints[i], ends) >= gate.overlap_m
    return out


def match_pairs(a: ScanLines, b: ScanLines, gate: Gate | None = None) -> Pairs:
    """The unambiguous pairs between two scans' lines, both placed at their reference poses."""
    gate = gate or Gate()
    if a.lines.shape[0] == 0 or b.lines.shape[0] == 0:
        return Pairs.empty()
    wide = _candidates(a, b, gate, gate.ambiguity)
    narrow = _candidates(a, b, gate, 1.0)
    unique = (
        narrow & (wide.sum(axis=1, keepdims=True) == 1) & (wide.sum(axis=0, keepdims=True) == 1)
    )
    vs, terms, length, rng, pts = [], [], [], [], []
    for i, j in zip(*np.nonzero(unique), strict=True):
        v, t = _pair_terms(a, b, int(i), int(j))
        vs.append(v)
        terms.append(t)
        la = float(np.linalg.norm(a.endpoints[i, 1] - a.endpoints[i, 0]))
        lb = float(np.linalg.norm(b.endpoints[j, 1] - b.endpoints[j, 0]))
        length.append(min(la, lb))
        ra = float(np.linalg.norm(a.endpoints[i].mean(axis=0)))
        rb = float(np.linalg.norm(b.endpoints[j].mean(axis=0)))
        rng.append(max(ra, rb))
        pts.append(min(a.points[i], b.points[j]))
    if not vs:
        return Pairs.empty()
    return Pairs(np.array(vs), np.array(terms), np.array(length), np.array(rng), np.array(pts))


def segment_point_counts(
    points_xy: FloatArray, lines: FloatArray, endpoints: FloatArray, tolerance_m: float
) -> FloatArray:
    """How many scan points lie within ``tolerance_m`` of each segment (on its line, between its
    end points): the extractor does not report its segments' point counts."""
    out = np.zeros(lines.shape[0])
    for k in range(lines.shape[0]):
        n = np.array([np.cos(lines[k, 1]), np.sin(lines[k, 1])])
        t = np.array([-n[1], n[0]])
        near = np.abs(points_xy @ n - lines[k, 0]) <= tolerance_m
        lo, hi = np.sort(endpoints[k] @ t)
        along = points_xy @ t
        out[k] = np.count_nonzero(near & (along >= lo - 1e-9) & (along <= hi + 1e-9))
    return out


# -- fit ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LineFit:
    model: NoiseModel
    outlier_share: float
    nll_per_pair: float
    pairs: int


def mixture_nll(pairs: Pairs, model: NoiseModel, outlier_share: float, density: float) -> float:
    """Mean negative log-likelihood of the innovations under (1 − ε)·N(0, S) + ε·uniform."""
    s = pairs.covariances(model)
    det = s[:, 0, 0] * s[:, 1, 1] - s[:, 0, 1] * s[:, 1, 0]
    if np.any(det <= 0.0):
        return float("inf")
    gauss = np.exp(-0.5 * pairs.nis(model)) / (2.0 * np.pi * np.sqrt(det))
    like = (1.0 - outlier_share) * gauss + outlier_share * density
    return float(-np.mean(np.log(np.maximum(like, 1e-300))))


def fit_line_noise(
    pairs: Pairs,
    reference: NoiseModel,
    gate: Gate | None = None,
    fit_scale: bool = True,
) -> LineFit:
    """Fit σ_ρ, σ_φ (and the C_fit scale if ``fit_scale``) and the outlier share by maximum
    likelihood; the reference's jitter is taken from ``reference`` (known, not fitted)."""
    if len(pairs) < 10:
        raise ValueError(f"too few pairs to fit the line noise ({len(pairs)})")
    gate = gate or Gate()
    density = gate.uniform_density

    def unpack(p: FloatArray) -> tuple[NoiseModel, float]:
        scale = float(np.exp(p[0])) if fit_scale else reference.fit_scale
        model = NoiseModel(
            scale,
            float(np.exp(p[1])),
            float(np.exp(p[2])),
            reference.ref_xy_m,
            reference.ref_theta_rad,
        )
        return model, float(1.0 / (1.0 + np.exp(-p[3])))

    def objective(p: FloatArray) -> float:
        model, eps = unpack(p)
        return mixture_nll(pairs, model, eps, density)

    start = np.array([0.0, np.log(0.01), np.log(np.deg2rad(0.3)), -3.0])
    best = None
    for scale0 in (0.0, np.log(4.0)):
        start[0] = scale0
        res = minimize(
            objective,
            start,
            method="Nelder-Mead",
            options={"xatol": 1e-4, "fatol": 1e-7, "maxiter": 4000},
        )
        if best is None or res.fun < best.fun:
            best = res
    assert best is not None
    model, eps = unpack(best.x)
    return LineFit(model, eps, float(best.fun), len(pairs))


def nis_summary(values: FloatArray) -> dict[str, float]:
    """NIS of 2-dof innovations: median / χ²(2) median (ideal 1), shares inside 95% / 99%."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0, "median_ratio": float("nan"), "in95": float("nan"), "in99": float("nan")}
    return {
        "n": int(v.size),
        "median_ratio": float(np.median(v) / chi2.ppf(0.5, 2)),
        "in95": float(np.mean(v <= chi2.ppf(0.95, 2))),
        "in99": float(np.mean(v <= chi2.ppf(0.99, 2))),
    }


# -- against a map fused from the earlier sightings ---------------------------------------------


def _world_observation(
    frame: ScanLines, k: int, model: NoiseModel
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Line k of ``frame`` in the world, its covariance (R and the pose jitter), end points."""
    line, f1, f2 = transform_line(frame.pose, frame.lines[k])
    r = model.fit_scale * frame.covariances[k] + np.diag(
        [model.sigma_rho_m**2, model.sigma_phi_rad**2]
    )
    ref = np.diag([model.ref_xy_m**2, model.ref_xy_m**2, model.ref_theta_rad**2])
    ends = np.array([_compose(frame.pose, e) for e in frame.endpoints[k]])
    return line, f2 @ r @ f2.T + f1 @ ref @ f1.T, ends


def _aligned(z: FloatArray, cov: FloatArray, target: FloatArray) -> tuple[FloatArray, FloatArray]:
    """z − target with z re-expressed in target's convention, and cov in that convention."""
    dphi = float(wrap_angle(z[1] - target[1]))
    if abs(dphi) > np.pi / 2:
        d = np.diag([-1.0, 1.0])
        return np.array([-z[0] - target[0], float(wrap_angle(dphi - np.pi))]), d @ cov @ d
    return np.array([z[0] - target[0], dphi]), cov


class _Walls:
    """The fused map lines as growing arrays (a vectorized gate over all of them)."""

    def __init__(self) -> None:
        self.n = 0
        self.line = np.zeros((64, 2))
        self.cov = np.zeros((64, 2, 2))
        self.ends = np.zeros((64, 2, 2))
        self.sightings = np.zeros(64, dtype=np.int64)

    def add(self, line: FloatArray, cov: FloatArray, ends: FloatArray) -> None:
        if self.n == self.line.shape[0]:
            for name in ("line", "cov", "ends", "sightings"):
                old = getattr(self, name)
                setattr(self, name, np.concatenate([old, np.zeros_like(old)]))
        self.line[self.n], self.cov[self.n], self.ends[self.n] = line, cov, ends
        self.sightings[self.n] = 1
        self.n += 1

    def near(self, z: FloatArray, ends: FloatArray, gate: Gate) -> list[int]:
        """Walls within ``gate.ambiguity``× the gate of z whose extents overlap ``ends``."""
        line = self.line[: self.n]
        dphi = wrap_angle(z[1] - line[:, 1])
        flip = np.abs(dphi) > np.pi / 2
        dphi = np.where(flip, wrap_angle(dphi - np.pi), dphi)
        drho = np.where(flip, -z[0], z[0]) - line[:, 0]
        close = (np.abs(dphi) < gate.ambiguity * gate.phi_rad) & (
            np.abs(drho) < gate.ambiguity * gate.rho_m
        )
        return [
            int(i)
            for i in np.nonzero(close)[0]
            if _overlap(line[i], self.ends[i], ends) >= gate.overlap_m
        ]

    def fuse(self, i: int, v: FloatArray, w: FloatArray, ends: FloatArray) -> float:
        """Kalman-fuse an aligned sighting (innovation v, covariance w) into wall i; its NIS."""
        s = self.cov[i] + w
        nis = float(v @ np.linalg.solve(s, v))
        gain = self.cov[i] @ np.linalg.inv(s)
        line = self.line[i] + gain @ v
        line[1] = float(wrap_angle(line[1]))
        cov = (np.eye(2) - gain) @ self.cov[i]
        self.line[i], self.cov[i] = line, 0.5 * (cov + cov.T)
        t = np.array([-np.sin(line[1]), np.cos(line[1])])
        n = np.array([np.cos(line[1]), np.sin(line[1])])
        along = np.concatenate([self.ends[i] @ t, ends @ t])
        self.ends[i] = np.array([line[0] * n + along.min() * t, line[0] * n + along.max() * t])
        self.sightings[i] += 1
        return nis


def map_innovations(
    frames: list[ScanLines], model: NoiseModel, gate: Gate | None = None
) -> tuple[FloatArray, FloatArray]:
    """NIS of each sighting against the map line fused (Kalman, at the reference poses, with
    ``model``) from all earlier unambiguous sightings of that wall, and the number of those
    sightings. This is the filter's view with the pose error removed: if the observation errors
    of one wall are correlated over time, the fused line's covariance shrinks like 1/N but its
    error does not, and the NIS grows with N."""
    gate = gate or Gate()
    walls = _Walls()
    nis_out: list[float] = []
    count_out: list[int] = []
    for frame in frames:
        fresh = []
        for k in range(frame.lines.shape[0]):
            z, w, ends = _world_observation(frame, k, model)
            near = walls.near(z, ends, gate)
            if not near:
                fresh.append((z, w, ends))
                continue
            if len(near) > 1:
                continue
            i = near[0]
            v, w_al = _aligned(z, w, walls.line[i])
            if abs(v[1]) >= gate.phi_rad or abs(v[0]) >= gate.rho_m:
                continue
            count_out.append(int(walls.sightings[i]))
            nis_out.append(walls.fuse(i, v, w_al, ends))
        for z, w, ends in fresh:
            walls.add(z, w, ends)
    return np.array(nis_out), np.array(count_out, dtype=float)
