"""What the filter reports: step outputs, map snapshots, the run's history and Result, NEES,
and the scoring of associations against the simulator's (or the dataset's) truth labels.

Nothing here changes x or P; it reads the joint state through :class:`JointState`'s views.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from lineslam.config import Config
from lineslam.features.base import FeatureKind, FloatArray
from lineslam.geometry import stacked_segments, wrap_angle
from lineslam.records import LineObservations, PointObservations, ScanRecord, TruthMap
from lineslam.slam.state import JointState

if TYPE_CHECKING:
    from lineslam.slam.associate import Association, Compatibility

TIMING_KEYS = ("predict", "associate", "update", "augment", "step")


@dataclass(frozen=True)
class MapSnapshot:
    """The confirmed map at one instant (values and marginal covariances; not P)."""

    ids: np.ndarray  # (n,)
    kinds: np.ndarray  # (n,) FeatureKind values
    values: FloatArray  # (n, 2) lines (ρ, φ) or points (x, y), world frame
    covariances: FloatArray  # (n, 2, 2)
    extents: FloatArray  # (n, 2, 2) world endpoints of each line's observed part (NaN: none)
    observed: np.ndarray  # (n,) times observed
    truth_ids: np.ndarray  # (n,) true landmark each was created from (−1: unknown)
    tentative: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))  # (t, 2) lines
    #: (2n, 2n) joint covariance of the features above, cross terms included (the run's final
    #: map only: the σ of two lines' separation needs their cross covariance; None: not kept).
    joint_covariance: FloatArray | None = None

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @property
    def lines(self) -> FloatArray:
        return self.values[self.kinds == FeatureKind.LINE]


@dataclass(frozen=True)
class StepOutput:
    """Everything about one filter step that a viewer, a recorder or a node needs."""

    index: int
    stamp: float
    pose: FloatArray
    pose_covariance: FloatArray
    odometry_pose: FloatArray  # dead reckoning in the map frame
    truth_pose: FloatArray | None
    map: MapSnapshot
    observations: LineObservations | None
    point_observations: PointObservations | None
    associations: np.ndarray  # (m, 2): observation index, feature id (lines then points)
    new_feature_ids: list[int]
    scan: ScanRecord | None
    nees: float
    nis: float
    nis_dof: int
    timings: dict[str, float]
    deleted_feature_ids: list[int] = field(default_factory=list)
    #: Duplicate copies fused into an older line at this step (slam/fuse.py), and deleted.
    fused_feature_ids: list[int] = field(default_factory=list)
    motion_source: str = "odometry"  # "icp" when the step's motion came from scan matching
    #: (observation, feature id) of line sightings that made a new line or sighted a tentative
    #: one (``associations`` holds the updates of confirmed features).
    line_sightings: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=int))


@dataclass
class AssociationCounts:
    """Association quality, known only when the source labels observations with truth.

    A pairing is *wrong* when the feature's truth id — the label of the observation that
    created it — differs from the observation's label. A feature created from one landmark's
    sighting that ends up standing for a neighbour (MRCLAM's clusters) makes every later
    pairing with that neighbour wrong; ``wrong_by_majority`` judges each pairing instead
    against the label most of its feature's pairings carry (the feature's identity by vote),
    for comparison.
    """

    correct: int = 0
    wrong: int = 0
    missed: int = 0
    duplicates: int = 0
    #: Ambiguous sightings that updated the robot against their candidate set without being
    #: paired (points.ambiguous_update): neither pairings nor wrong.
    blended: int = 0
    #: Feature id → how many of its judged pairings carried each observation label.
    labels_by_feature: dict[int, Counter[int]] = field(default_factory=dict)

    @property
    def wrong_by_majority(self) -> int:
        """Pairings whose label is not the most common one among their feature's pairings."""
        return sum(
            sum(tally.values()) - tally.most_common(1)[0][1]
            for tally in self.labels_by_feature.values()
            if tally
        )

    def score(
        self,
        state: JointState,
        assoc: Association,
        compat: Compatibility,
        labels: np.ndarray,
        mapped: set[int],
        skip_unlabelled: bool,
    ) -> None:
        """Count the pairs whose feature was made from the observation's landmark (correct)
        or from another (wrong), and the unpaired observations of mapped landmarks (missed).

        ``labels`` are the observations' truth ids; ``mapped`` the truth ids already in the
        map; ``skip_unlabelled``: pairs of observations labelled −1 are not judged.
        """
        for i, col in assoc.pairs:
            if skip_unlabelled and int(labels[i]) < 0:
                continue
            j = int(compat.feature_indices[col])
            tally = self.labels_by_feature.setdefault(state.features[j].id, Counter())
            tally[int(labels[i])] += 1
            if state.features[j].truth_id == int(labels[i]):
                self.correct += 1
            else:
                self.wrong += 1
        for i in assoc.new + assoc.ambiguous:
            if int(labels[i]) in mapped:
                self.missed += 1

    def count_duplicates(self, labels: Iterable[int], mapped: set[int]) -> None:
        """New features made from landmarks the map already holds."""
        self.duplicates += sum(1 for t in labels if t >= 0 and t in mapped)


@dataclass
class Result:
    """A whole run."""

    config: Config
    source_name: str
    stamps: FloatArray
    poses: FloatArray
    covariances: FloatArray
    odometry_poses: FloatArray
    truth_stamps: FloatArray
    truth_poses: FloatArray
    step_truth: FloatArray  # (K, 3) truth at each step (NaN where unknown)
    map: MapSnapshot
    truth_map: TruthMap | None
    n_features: np.ndarray  # (K,) confirmed features after each step
    nees: FloatArray  # (K,) NaN where truth is unknown
    nis: FloatArray
    nis_dof: np.ndarray
    timings: dict[str, FloatArray]
    associations: AssociationCounts
    runtime_s: float
    observed_truth_ids: set[int]
    interrupted: bool = False

    @property
    def steps(self) -> int:
        return int(self.stamps.shape[0])

    @property
    def data_duration_s(self) -> float:
        return float(self.stamps[-1] - self.stamps[0]) if self.steps > 1 else 0.0


# -- the map as the outside sees it ---------------------------------------------------------


def snapshot(state: JointState, joint: bool = False) -> MapSnapshot:
    """The confirmed map of ``state`` now (tentative lines only as their values); ``joint``
    also keeps the confirmed features' joint covariance (O(n²) memory: final maps only)."""
    everything = state.features
    keep = [i for i, f in enumerate(everything) if f.confirmed]
    tentative = (
        [i for i, f in enumerate(everything) if not f.confirmed]
        if len(keep) < len(everything)
        else []
    )
    features = [everything[i] for i in keep]
    n = len(keep)
    values = state.feature_values(keep).reshape(n, 2)
    extents = stacked_segments([f.extent for f in features])
    # One table of the per-feature integers: id, kind, times observed, truth id.
    table = np.array(
        [(f.id, int(f.kind), f.observed, f.truth_id) for f in features], dtype=int
    ).reshape(n, 4)
    kinds = table[:, 1].copy()
    # The line estimate moves after the extent was last grown: keep it on the line.
    cos, sin = np.cos(values[:, 1]), np.sin(values[:, 1])
    offset = extents[:, :, 0] * cos[:, None] + extents[:, :, 1] * sin[:, None] - values[:, :1]
    shift = np.where((kinds == FeatureKind.LINE)[:, None], offset, 0.0)  # (n, 2)
    extents[:, :, 0] -= shift * cos[:, None]
    extents[:, :, 1] -= shift * sin[:, None]
    return MapSnapshot(
        ids=table[:, 0].copy(),
        kinds=kinds,
        values=values,
        covariances=state.feature_covariances(keep).reshape(n, 2, 2),
        extents=extents,
        observed=table[:, 2].copy(),
        truth_ids=table[:, 3].copy(),
        tentative=state.feature_values(tentative).reshape(-1, 2),
        joint_covariance=_joint_covariance(state, keep) if joint else None,
    )


def _joint_covariance(state: JointState, keep: list[int]) -> FloatArray:
    idx = np.asarray(keep, dtype=int)
    rows = (JointState.offset(0) + 2 * idx[:, None] + np.arange(2)).ravel()
    return state.covariance_block(rows)


def empty_map() -> MapSnapshot:
    return MapSnapshot(
        ids=np.zeros(0, dtype=int),
        kinds=np.zeros(0, dtype=int),
        values=np.zeros((0, 2)),
        covariances=np.zeros((0, 2, 2)),
        extents=np.zeros((0, 2, 2)),
        observed=np.zeros(0, dtype=int),
        truth_ids=np.zeros(0, dtype=int),
    )


# -- truth ----------------------------------------------------------------------------------


class TruthTrack:
    """Ground-truth poses as they arrive (at their own rate), interpolated at step instants."""

    def __init__(self, keep: int | None = None) -> None:
        """``keep``: only about the latest ``keep`` records are kept (None: all)."""
        self._poses: list[tuple[float, FloatArray]] = []
        self._keep = keep

    def __bool__(self) -> bool:
        return bool(self._poses)

    def add(self, stamp: float, pose: FloatArray) -> None:
        self._poses.append((stamp, np.asarray(pose, dtype=float)))
        if self._keep is not None and len(self._poses) > 2 * self._keep:
            del self._poses[: -self._keep]

    @property
    def latest(self) -> tuple[float, FloatArray]:
        return self._poses[-1]

    def at(self, stamp: float) -> FloatArray | None:
        """Truth at ``stamp``: the latest record if it is that instant, else interpolated
        between the two records around it; None when no record brackets it."""
        if not self._poses:
            return None
        t_last, p_last = self._poses[-1]
        if abs(t_last - stamp) < 1e-9:
            return p_last
        for k in range(len(self._poses) - 1, 0, -1):
            t0, p0 = self._poses[k - 1]
            t1, p1 = self._poses[k]
            if t0 <= stamp <= t1:
                a = (stamp - t0) / (t1 - t0) if t1 > t0 else 0.0
                d = p1 - p0
                d[2] = wrap_angle(d[2])
                out = p0 + a * d
                out[2] = wrap_angle(out[2])
                return out
            if t1 < stamp:
                break
        return None

    def sorted_arrays(self) -> tuple[FloatArray, FloatArray]:
        """(stamps (T,), poses (T, 3)) in time order."""
        truth = sorted(self._poses, key=lambda item: item[0])
        return (
            np.array([t for t, _ in truth], dtype=float),
            np.array([p for _, p in truth]).reshape(-1, 3),
        )


def nees(error: FloatArray, covariance: FloatArray) -> FloatArray:
    """Normalized estimation error squared eᵀ P⁻¹ e for stacks of errors (…, d) and (…, d, d)."""
    e = np.asarray(error, dtype=float)
    p = np.asarray(covariance, dtype=float)
    sol = np.linalg.solve(p, e[..., None])[..., 0]
    return np.asarray(np.sum(e * sol, axis=-1))


def pose_errors(estimate: FloatArray, truth: FloatArray) -> FloatArray:
    """x̂ − x for poses (…, 3), heading wrapped."""
    e = np.asarray(estimate, dtype=float) - np.asarray(truth, dtype=float)
    e[..., 2] = wrap_angle(e[..., 2])
    return e


def pose_nees(pose: FloatArray, covariance: FloatArray, truth: FloatArray) -> float:
    """The robot pose's NEES (3 dof); NaN for a singular P."""
    try:
        return float(nees(pose_errors(pose, truth), covariance))
    except np.linalg.LinAlgError:
        return np.nan


# -- scoring against truth labels -----------------------------------------------------------


def mapped_truth(
    state: JointState, kind: FeatureKind | None = None, confirmed_only: bool = True
) -> set[int]:
    """Truth ids the map already holds (of one kind, or of all kinds when None)."""
    return {
        f.truth_id
        for f in state.features
        if f.truth_id >= 0
        and (kind is None or f.kind == kind)
        and (f.confirmed or not confirmed_only)
    }


def feature_pairs(
    state: JointState, groups: Sequence[tuple[Compatibility, Sequence[tuple[int, int]]]]
) -> list[tuple[int, int]]:
    """(observation, feature id) of each pair, observations numbered across the groups (the
    kinds of one instant: lines, then points) as a StepOutput reports them."""
    offset = 0
    out: list[tuple[int, int]] = []
    for compat, pairs in groups:
        out += [(offset + i, state.features[int(compat.feature_indices[c])].id) for i, c in pairs]
        offset += compat.shape[0]
    return out


# -- the run's history ----------------------------------------------------------------------


class History:
    """Per-step values kept for the Result."""

    def __init__(self) -> None:
        self.stamps: list[float] = []
        self.poses: list[FloatArray] = []
        self.covariances: list[FloatArray] = []
        self.odometry: list[FloatArray] = []
        self.truth: list[FloatArray] = []
        self.n_features: list[int] = []
        self.nees: list[float] = []
        self.nis: list[float] = []
        self.nis_dof: list[int] = []
        self.timings: dict[str, list[float]] = {k: [] for k in TIMING_KEYS}
        self.started = time.perf_counter()

    def __len__(self) -> int:
        return len(self.stamps)

    def append(self, out: StepOutput, n_features: int) -> None:
        self.stamps.append(out.stamp)
        self.poses.append(out.pose)
        self.covariances.append(out.pose_covariance)
        self.odometry.append(out.odometry_pose)
        truth = out.truth_pose
        self.truth.append(np.full(3, np.nan) if truth is None else truth.copy())
        self.n_features.append(n_features)
        self.nees.append(out.nees)
        self.nis.append(out.nis)
        self.nis_dof.append(out.nis_dof)
        for k in TIMING_KEYS:
            self.timings[k].append(out.timings[k])

    def replace_recent(self, poses: Sequence[tuple[FloatArray, FloatArray]]) -> None:
        """The last len(poses) steps' pose and covariance replaced (oldest first): the
        multiple-hypothesis filter's best branch rewrites the steps it has not committed."""
        k = min(len(poses), len(self.poses))
        for offset, (pose, cov) in enumerate(poses[len(poses) - k :]):
            self.poses[len(self.poses) - k + offset] = pose
            self.covariances[len(self.covariances) - k + offset] = cov

    def result(
        self,
        config: Config,
        source_name: str,
        truth: TruthTrack,
        final_map: MapSnapshot,
        truth_map: TruthMap | None,
        counts: AssociationCounts,
        observed_truth: set[int],
    ) -> Result:
        k = len(self.stamps)
        truth_stamps, truth_poses = truth.sorted_arrays()
        return Result(
            config=config,
            source_name=source_name,
            stamps=np.array(self.stamps, dtype=float),
            poses=np.array(self.poses).reshape(k, 3),
            covariances=np.array(self.covariances).reshape(k, 3, 3),
            odometry_poses=np.array(self.odometry).reshape(k, 3),
            truth_stamps=truth_stamps,
            truth_poses=truth_poses,
            step_truth=np.array(self.truth).reshape(k, 3),
            map=final_map,
            truth_map=truth_map,
            n_features=np.array(self.n_features, dtype=int),
            nees=np.array(self.nees, dtype=float),
            nis=np.array(self.nis, dtype=float),
            nis_dof=np.array(self.nis_dof, dtype=int),
            timings={key: np.array(v) for key, v in self.timings.items()},
            associations=counts,
            runtime_s=time.perf_counter() - self.started,
            observed_truth_ids=set(observed_truth),
        )
