"""Validated configuration (pydantic), loadable from YAML; every default works out of the box.

Angles are given in degrees here (the edge) and converted to radians where they are used.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import Field, ValidationError, field_validator, model_validator

from lineslam.errors import ConfigError
from lineslam.frontend.heading_check import HeadingCheckParams
from lineslam.frontend.icp import IcpParams
from lineslam.frontend.icp_failure import IcpRecoveryParams
from lineslam.frontend.line_extraction import LineExtractionParams
from lineslam.frontend.scan_to_map import ScanToMapParams
from lineslam.settings import Settings
from lineslam.sim.robot import SimConfig
from lineslam.sources.base import SourceOptions

Stage = Literal["predict", "augment", "slam"]


class MotionConfig(Settings):
    """Odometry noise: σ per step, optionally growing with distance and rotation travelled.

    σ_xy = sigma_xy_m + xy_per_m · d,   σ_θ = sigma_theta_deg + theta_per_rad_deg · |Δθ|
                                          + theta_per_m_deg · d      (d: distance of the step)

    plus random-walk variances that add up over the step's travel, so that they do not depend
    on how often the filter steps (σ linear in the step's travel does: the same path in two
    steps gives half the variance of one step):

    σ_xy² += xy_variance_per_m · d,   σ_θ² += theta_variance_per_rad_deg2 · |Δθ|
                                              + theta_variance_per_m_deg2 · d
    """

    sigma_xy_m: float = Field(0.025, ge=0.0)
    sigma_theta_deg: float = Field(2.0, ge=0.0)
    xy_per_m: float = Field(0.0, ge=0.0)
    theta_per_rad_deg: float = Field(0.0, ge=0.0)
    theta_per_m_deg: float = Field(0.0, ge=0.0)
    #: Random-walk terms (m² per m, °² per rad, °² per m of travel); 0: off.
    xy_variance_per_m: float = Field(0.0, ge=0.0)
    theta_variance_per_rad_deg2: float = Field(0.0, ge=0.0)
    theta_variance_per_m_deg2: float = Field(0.0, ge=0.0)
    model: Literal["odometry", "icp", "scan_to_map"] = "odometry"
    #: Scan matching when ``model`` is "icp" (see lineslam.frontend.icp).
    icp: IcpParams = IcpParams()
    #: ICP's gross-failure recovery: extra seeds chosen by a robust score, and a covariance
    #: widened at low overlap (lineslam.frontend.icp_failure; off unless configured).
    icp_recovery: IcpRecoveryParams = IcpRecoveryParams()
    #: A second opinion on a match's heading from the odometry and the scans' lines; a doubted
    #: heading gets a wider Q (lineslam.frontend.heading_check; off unless configured).
    heading_check: HeadingCheckParams = HeadingCheckParams()
    #: Scan-to-map matching when ``model`` is "scan_to_map" (lineslam.frontend.scan_to_map).
    scan_to_map: ScanToMapParams = ScanToMapParams()
    #: ICP: use the odometry increment and its Q (above) as a prior, not only as the seed, so
    #: directions the scans leave unconstrained (corridors) follow the odometry.
    icp_prior: bool = True
    #: The share of a matched step's covariance Q that is the match's own white error e_k
    #: against its local map (0: off, every step's error independent). Local-map matching
    #: undoes an error at the next match: u_k's error is e_k − e_{k−1} + w_k, so its lag-1
    #: autocorrelation is −share/2 (measured −0.22…−0.34: share ≈ 0.45–0.7) and only w_k,
    #: (1 − share)·Q, accumulates. The filter then predicts with (1 − share)·Q and every
    #: observation of the instant sees the pose through the common e_k, Σ_e = share·Q/2
    #: (slam/match_error.py; docs/theory.md §13). Matched steps only (ICP, scan to map).
    match_error_share: float = Field(0.0, ge=0.0, lt=1.0)
    #: With ``match_error_share``: gate with Σ_e in the pose's covariance too (the
    #: observations' marginal innovation covariance), not only in the update.
    match_error_in_gate: bool = True

    def covariance(self, u: np.ndarray, random_walk: bool = True) -> np.ndarray:
        """Q for one increment u = (dx, dy, dθ); ``random_walk`` False: without the
        random-walk terms (a caller that propagates them along the path itself)."""
        d = float(np.hypot(u[0], u[1]))
        s_xy = self.sigma_xy_m + self.xy_per_m * d
        s_th = np.deg2rad(
            self.sigma_theta_deg
            + self.theta_per_rad_deg * abs(float(u[2]))
            + self.theta_per_m_deg * d
        )
        q = np.diag([s_xy**2, s_xy**2, s_th**2])
        return q + self.random_walk_covariance(u) if random_walk else q

    @property
    def has_random_walk(self) -> bool:
        return (
            self.xy_variance_per_m > 0.0
            or self.theta_variance_per_rad_deg2 > 0.0
            or self.theta_variance_per_m_deg2 > 0.0
        )

    def random_walk_covariance(self, u: np.ndarray) -> np.ndarray:
        """The random-walk part of Q for increment u: additive over the path."""
        d = float(np.hypot(u[0], u[1]))
        var_xy = self.xy_variance_per_m * d
        var_th = np.deg2rad(1.0) ** 2 * (
            self.theta_variance_per_rad_deg2 * abs(float(u[2])) + self.theta_variance_per_m_deg2 * d
        )
        return np.diag([var_xy, var_xy, var_th])


class AssociationConfig(Settings):
    """Mahalanobis gating at the χ²(2) quantile of ``confidence`` (the lab's chi_thres).

    An observation that passes no gate becomes a new feature only when it is also outside the
    much wider ``new_feature_confidence`` gate of every feature: a correct pairing fails the
    association gate with probability 1 − confidence, and each such miss would otherwise add a
    duplicate of a wall already mapped. Observations in between are ignored for this scan.
    """

    method: Literal["nn", "jcbb"] = "nn"
    #: 0.999 for the simulated world, whose observations are exactly Gaussian: at 0.95 one
    #: heading error of ~2.5σ pushes every line out of its gate at once and a run can lose
    #: track (50 seeded 1-lap runs: ANEES 4.97 at 0.95, 3.14 at 0.999). Real logs, with
    #: outliers, use 0.95 (sources/recommended.py).
    confidence: float = Field(0.999, gt=0.0, lt=1.0)
    new_feature_confidence: float = Field(0.9999, gt=0.0, lt=1.0)
    #: Lines: an observed segment may pair with a line feature only if, placed on that line,
    #: it lies within this distance of the feature's observed extent (None: infinite lines,
    #: as in the lab). Distinct collinear walls (pillars in a row, the two sides of a corridor
    #: seen far apart) otherwise merge into one feature whose extent spans the building.
    max_segment_gap_m: float | None = Field(1.0, gt=0.0)
    #: Lines: model error of a wall, added (as σ², independent of the fit) to the covariance
    #: of every observed line. The fit's covariance treats beams as independent and shrinks
    #: like 1/n, but real walls are not planes and neighbouring beams' errors are correlated.
    line_sigma_rho_m: float = Field(0.0, ge=0.0)
    line_sigma_phi_deg: float = Field(0.0, ge=0.0)
    #: Wall unevenness δ (m) seen by one segment: a segment of length L fitted to a wall whose
    #: surface wanders by δ has an orientation error of about δ / L, so (δ / L)² is added to
    #: the φ variance of the wall model error (turned about the segment's middle, like
    #: ``line_sigma_phi_deg``). 0: off.
    line_unevenness_m: float = Field(0.0, ge=0.0)
    #: The turn of the wall model error is about the observed segment's middle ("segment"),
    #: or about the line's foot point ("foot", the ρ, φ axes: as before issue 11's second
    #: session; it inflates far segments' offsets by their distance along the line).
    line_model_error_about: Literal["segment", "foot"] = "segment"
    #: Lines: correlation ρ of the wall model error between consecutive sightings of one line
    #: (the same stretch of wall seen again). A sighting of a line also updated at the
    #: previous step has its model-error covariance scaled by (1 + ρ) / (1 − ρ) in the update
    #: (the AR(1) effective-sample-size rule; slam/repeats.py). 0: off (independent sightings).
    line_repeat_correlation: float = Field(0.0, ge=0.0, lt=1.0)
    #: Lines: with it set, that correlation decays as exp(−d / this length) with the distance
    #: d (m) the robot moved since the previous step (None: the same at every step).
    line_repeat_length_m: float | None = Field(None, gt=0.0)
    #: Lines: at a revisit, search the scan's unmatched lines again among the old lines near
    #: the robot (last seen ≥ ``revisit_after_steps`` ago) with the pose covariance inflated by
    #: these σ, accepting a jointly compatible set of ≥ ``revisit_min_pairs`` pairings whose
    #: walls span ≥ ``revisit_min_spread_deg`` (lineslam.slam.revisit).
    revisit: bool = False
    revisit_after_steps: int = Field(50, ge=1)
    revisit_sigma_xy_m: float = Field(0.5, ge=0.0)
    revisit_sigma_theta_deg: float = Field(5.0, ge=0.0)
    #: Lines: the revisit search (and its verification) also scales the robot's own σ by this
    #: factor (variances × factor², added on P's diagonal), for a filter whose pose σ is too
    #: small by a calibrated factor (issue 11: on the Infinite Corridor the copies were made
    #: 4.4–5.7 m from their twins' poses with σ 0.1–1.5 m). 1.0: off.
    revisit_sigma_scale: float = Field(1.0, ge=1.0)
    #: Lines: the revisit search's radius: old lines whose mapped extent comes this close to
    #: the robot (None: ``map.view_range_m``). Outdoors the scan sees walls beyond the view
    #: range: on Freiburg campus the copies' twins were a median 28 m away (issue 11).
    revisit_radius_m: float | None = Field(None, gt=0.0)
    revisit_min_pairs: int = Field(3, ge=1)
    revisit_min_spread_deg: float = Field(30.0, ge=0.0, le=90.0)
    #: Lines: geometric verification of a revisit hypothesis before it is applied (None: off).
    #: The pose the hypothesis implies (its pairings with the current pose as a prior of the
    #: inflated covariance) must place clearly more of the scan on the map than the current
    #: pose does: the length of the scan's unmatched segments whose endpoints both lie within
    #: ``revisit_verify_tolerance_m`` of a confirmed line, the segment within
    #: ``revisit_verify_gap_m`` of its extent along the line, must grow by at least this many
    #: metres (slam/revisit.py verify_revisit). The gap is wider than the ordinary extent gate
    #: (``max_segment_gap_m``): on return the robot often sees a wall beyond what was mapped
    #: of it (CSAIL's closing segment lies 1.03 m past its old extent at gate 0.96).
    revisit_verify_gain_m: float | None = Field(None, ge=0.0)
    revisit_verify_tolerance_m: float = Field(0.1, gt=0.0)
    revisit_verify_gap_m: float = Field(1.5, ge=0.0)
    #: Lines: fuse duplicate features (lineslam.slam.fuse) every ``fuse_every_steps`` steps
    #: and right after a revisit closure: two confirmed lines whose difference is χ²(2)
    #: compatible at ``fuse_confidence`` under the joint covariance (cross terms included; a
    #: per-axis σ ``fuse_floor_*`` may be added to it) and whose extents lie within
    #: ``fuse_max_gap_m`` of each other along the line become one (the younger is deleted),
    #: the pairs fused at once being jointly compatible.
    fuse: bool = False
    fuse_every_steps: int = Field(10, ge=1)
    fuse_confidence: float = Field(0.99, gt=0.0, lt=1.0)
    fuse_max_gap_m: float = Field(0.5, ge=0.0)
    fuse_floor_rho_m: float = Field(0.0, ge=0.0)
    fuse_floor_phi_deg: float = Field(0.0, ge=0.0)
    #: Never fuse two lines last seen at the same step: two segments of one scan, two walls.
    fuse_skip_seen_together: bool = True
    #: Lines: withhold (as ambiguous) a pairing the scan does not decide (slam/contested.py):
    #: the sighting lies inside the gates of two lines that the map tells apart (their
    #: difference fails the ``fuse_confidence`` test); or the line lies inside the gates of two
    #: sightings that overlap along it (two parallel segments side by side).
    contested_lines: bool = False
    contested_segments: bool = False
    #: Lines, with ``contested_lines``: a rival line whose D² exceeds the pick's by this much
    #: or more does not contest it (None: every rival inside the gate does).
    contested_margin: float | None = Field(None, gt=0.0)
    #: JCBB: hypotheses tested per scan before it falls back to nearest neighbour.
    jcbb_max_nodes: int = Field(5000, ge=1)
    #: Known association: point observations with an id ≥ 0 (a barcode, a landmark id) are
    #: paired with the feature created from that id, new ids are augmented; observations with
    #: id −1 still go through ``method``. Lines are always associated by ``method``.
    known: bool = False
    #: Known association: reject a pairing whose D² exceeds the χ²(2) quantile of this
    #: confidence (a misread id or a gross outlier), None: accept every known pairing.
    known_outlier_confidence: float | None = Field(None, gt=0.0, lt=1.0)


class MapConfig(Settings):
    """Tentative features and deletion.

    Lines only: a new line enters the joint state (x and P) at its first sighting, as a
    *tentative* feature — neither associated for updates, drawn nor counted — and is confirmed
    at its ``min_observations``-th sighting, which is also its first update. Tentative lines not
    seen for ``tentative_timeout_steps`` steps leave x and P (lineslam.slam.map). Points always
    enter confirmed (their sources label them or hardly clutter them); 1 turns the tentative
    stage off. ``max_misses`` (None: never) deletes features predicted in view but not
    observed that many times in a row (a line needs the step's scan to be judged in view: its
    observed extent within ``view_range_m``, unoccluded; a point within range and field of
    view).
    """

    min_observations: int = Field(1, ge=1)
    tentative_timeout_steps: int = Field(10, ge=1)
    #: Lines: a sighting that pairs with no tentative line but lies inside one's
    #: ``association.new_feature_confidence`` gate (or lost it to another sighting of the
    #: scan) is ambiguous and dropped, as against confirmed lines, rather than made a second
    #: tentative copy of that wall (False: only the pairing gate is asked).
    tentative_new_gate: bool = False
    #: Lines: the scan's association decides "new" against the pose before the scan's update;
    #: with this, each such sighting is compared again after the update with the confirmed
    #: lines, and one now inside a line's ``new_feature_confidence`` gate is ambiguous and
    #: dropped rather than a copy of that line.
    recheck_new_after_update: bool = False
    max_misses: int | None = Field(None, ge=1)
    #: A feature unseen for this many steps or more is not counted as missed (None: always
    #: judged): on return to a place mapped long ago, the old walls fall outside their gates
    #: because of the robot's own pose error, and they are what closes the loop.
    keep_unseen_after_steps: int | None = Field(None, ge=1)
    view_range_m: float = Field(8.0, gt=0.0)
    #: Points: field of view (centred ahead) inside which a point counts as in view.
    view_fov_deg: float = Field(360.0, gt=0.0, le=360.0)
    #: Lines: unoccluded length of the observed extent, within range, needed to be "in view"
    #: (at least the extractor's min_length_m).
    min_visible_length_m: float = Field(0.5, ge=0.0)
    #: Lines: a beam reading shorter than the predicted distance by more than this means
    #: something stands in front of the line (occlusion).
    occlusion_margin_m: float = Field(0.3, gt=0.0)


class PointsConfig(Settings):
    """Point landmarks associated without ids (``association.known`` off, or id −1).

    Only point code reads this section, so line SLAM is unaffected by it. ``None`` fields fall
    back to the ``association`` section's value. An observation that pairs with no confirmed
    point becomes a new landmark only when it is outside the ``new_landmark_confidence`` gate
    of every point, confirmed or tentative: between the gates it is ambiguous, neither paired
    nor added (a sighting between two trees must not become a third). New points are tentative
    until seen ``min_observations`` times (they enter x and P at the first sighting, like
    tentative lines, and stay out of association and the map until confirmed); tentative points
    unseen for ``tentative_timeout_steps`` steps leave the state.

    ``window_scans`` > 1 delays the decision for scans with fewer than ``window_min_sightings``
    sightings: up to that many consecutive point scans are held, carried into the newest scan's
    robot frame with the odometry between them, and associated jointly (JCBB) as one scan, so
    that sightings of landmarks seen one at a time still constrain each other's pairings.
    """

    method: Literal["nn", "jcbb"] | None = None
    confidence: float | None = Field(None, gt=0.0, lt=1.0)
    new_landmark_confidence: float | None = Field(None, gt=0.0, lt=1.0)
    min_observations: int = Field(1, ge=1)
    tentative_timeout_steps: int | None = Field(None, ge=1)
    window_scans: int = Field(1, ge=1)
    window_min_sightings: int = Field(3, ge=1)
    #: JCBB: of hypotheses with equally many pairings take the smallest joint D², not the
    #: first found (the line path's rule, which favours the first sighting listed).
    break_ties: bool = False
    #: Keep only the pairings every best hypothesis shares (see point_association.py).
    unique_pairings: bool = False
    #: With ``unique_pairings``: a pairing of the best hypothesis is kept unless a tie without
    #: it comes within this much joint D² of the best (a likelihood ratio of exp(margin / 2));
    #: None: unless any tie lacks it.
    unique_pairings_margin: float | None = Field(None, ge=0.0)
    #: Ambiguous sightings (inside the pairing gate of at least ``ambiguous_min_candidates``
    #: confirmed points, unpaired) update the robot against their candidates' moment-matched
    #: observation (slam/ambiguous_sightings.py): "robot" moves the robot only (a consider
    #: update: no landmark moves), "joint" the whole state; never a pairing or a new landmark.
    #: (YAML reads a bare ``off`` as false: it is taken as "off".)
    ambiguous_update: Literal["off", "robot", "joint"] = "off"
    ambiguous_min_candidates: int = Field(2, ge=1)
    #: How the candidates weigh: by their likelihood (PDAF) or alike.
    ambiguous_weights: Literal["likelihood", "uniform"] = "likelihood"
    #: ... only while the robot's heading σ is at least this (degrees; None: always).
    ambiguous_min_heading_sigma_deg: float | None = Field(None, ge=0.0)
    #: ... not for a sighting inside this χ²(2) gate of a tentative point (None: no check).
    ambiguous_tentative_confidence: float | None = Field(None, gt=0.0, lt=1.0)
    #: ... the candidates' spread scaled like a repeated sighting's noise (its largest
    #: ``repeat_*`` variance scale): the same member of a cluster is seen again and again.
    ambiguous_spread_repeats: bool = False

    @field_validator("ambiguous_update", mode="before")
    @classmethod
    def _off_from_yaml_false(cls, value: object) -> object:
        return "off" if value is False else value

    #: The new-landmark gate ignores points paired with another sighting of the same scan.
    same_scan_exclusion: bool = False
    #: Tentative points are refined by each of their sightings (a consider update of the point
    #: alone: the robot and the map do not move) and a sighting counts only when it fits one
    #: tentative point alone (see point_association.decide_tentative_sightings).
    refine_tentatives: bool = False
    #: A scan's only pairing is not made when its predicted bearing σ (robot heading and
    #: landmark together) exceeds this (degrees): one sighting cannot check itself.
    lone_pairing_max_bearing_sigma_deg: float | None = Field(None, gt=0.0)
    #: A scan's only pairing is not made when another confirmed point is inside this χ²(2)
    #: gate (confidence) of the sighting: alone, a sighting cannot tell neighbours apart.
    lone_pairing_rival_confidence: float | None = Field(None, gt=0.0, lt=1.0)
    #: Two sightings of one scan inside the pairing gate of one confirmed point and of no other
    #: point (a point standing between two landmarks): the point leaves the map and both
    #: sightings become confirmed points (both members of the cluster, from the scan that sees
    #: them together).
    split_contested: bool = False
    #: ... and the split point's map information is kept: before it leaves, the statement
    #: "it lay between its two successors" (its offset from their midpoint ~ N(0, ¼ d dᵀ) for
    #: their separation d) updates the state. Without it the successors start from the robot's
    #: pose alone, and a point mapped early (the anchor) is lost when its cluster splits.
    split_contested_constraint: bool = False
    #: Re-localization after a gap: while the robot's heading σ exceeds this (degrees), point
    #: scans are held (up to ``relocalize_window_scans``) and decided together, and the window's
    #: JCBB hypothesis is applied only when it is unique: it pairs at least two landmarks and
    #: no hypothesis disjoint from it has more than its pairings − ``relocalize_margin``.
    relocalize_heading_sigma_deg: float | None = Field(None, gt=0.0)
    relocalize_window_scans: int = Field(6, ge=1)
    relocalize_margin: int = Field(2, ge=1)
    relocalize_min_landmarks: int = Field(1, ge=1)
    #: ... nor when it would turn the robot by more than this (degrees).
    relocalize_max_turn_deg: float | None = Field(None, gt=0.0)
    #: ... or, when larger, this fraction of the heading σ (a lost robot's true correction
    #: grows with its σ; a fixed bound would refuse it for good).
    relocalize_max_turn_sigma_fraction: float | None = Field(None, gt=0.0)
    #: Re-localization windows compare hypotheses by joint D² + this cost × their unpaired
    #: sightings (a fixed new-landmark / clutter charge, −2 log of a likelihood ratio) instead
    #: of by the number of pairings first; uniqueness then asks the best disjoint rival to
    #: score worse by cost × ``relocalize_margin``. None: most pairings first (JCBB).
    relocalize_unpaired_cost: float | None = Field(None, gt=0.0)
    #: Repeated sightings of one point have correlated errors (MRCLAM against Vicon: a
    #: landmark's range residuals at consecutive sightings correlate by 0.97 at 0.15 s, 0.74 at
    #: 1.8 s, 0.5 at 15 s; bearing by 0.6–0.67 up to 5 s). A pairing of a point that took a
    #: sighting Δt s before has the range (bearing) variance of its R scaled by (1 + ρ)/(1 − ρ),
    #: ρ = ``repeat_*_correlation`` · exp(−Δt / ``repeat_*_time_s``): the AR(1) effective
    #: sample size (slam/repeats.py). Also with ids (the update, not the gate). 0: off.
    repeat_range_correlation: float = Field(0.0, ge=0.0, lt=1.0)
    repeat_range_time_s: float = Field(10.0, gt=0.0)
    repeat_bearing_correlation: float = Field(0.0, ge=0.0, lt=1.0)
    repeat_bearing_time_s: float = Field(10.0, gt=0.0)
    #: Repeats inside a released window of held scans (points.window_scans, the
    #: re-localization window): a point paired with sightings of several of the window's scans
    #: takes the first as a sighting after its previous one and each later one as a repeat of
    #: the window's earlier scan (Δt between the scans' stamps), not all as fresh sightings at
    #: the newest scan's stamp. Off: the window's sightings count as independent.
    repeat_within_window: bool = False
    #: Short-term sighting tracks (slam/sighting_tracks.py): each sighting is linked to the
    #: last sighting of a track (carried with the odometry) inside the ``track_confidence``
    #: χ²(2) gate of their difference, whose variance is 2σ²(1 − ρ), ρ = ``track_*_correlation``
    #: · exp(−Δt / ``track_correlation_time_s``); tracks unseen ``track_max_gap_s`` end.
    #: Tentative points count only their own track's sightings; a sighting whose track is
    #: bound to a confirmed point pairs only with it.
    track_sightings: bool = False
    track_confidence: float = Field(0.99, gt=0.0, lt=1.0)
    track_max_gap_s: float = Field(2.0, gt=0.0)
    track_range_correlation: float = Field(0.97, ge=0.0, lt=1.0)
    track_bearing_correlation: float = Field(0.64, ge=0.0, lt=1.0)
    track_correlation_time_s: float = Field(11.0, gt=0.0)
    #: False: tracks decide only the tentative points' sightings; sightings of confirmed points
    #: are associated as without tracks.
    track_confirmed: bool = True
    #: A tracked sighting another confirmed point fits better (smaller D²) than its track's
    #: point is decided as an untracked one (its link may have joined two neighbours).
    track_yield_to_nearer: bool = False
    #: Link a scan's sightings jointly, with the odometry's heading error common to all
    #: tracks (slam/sighting_tracks.common_turn_distances).
    track_common_turn: bool = False
    #: A track is not continued when the odometry since its last sighting leaves its bearing
    #: σ above this (degrees): while the robot turns, one step's heading noise is as large as
    #: the bearing between two tubes of a cluster. None: always.
    track_max_carried_bearing_sigma_deg: float | None = Field(None, gt=0.0)
    #: A sighting of a track not yet bound to a feature is not paired when another confirmed
    #: point is inside this χ²(2) gate (confidence) of it: it cannot tell them apart. None: off.
    track_unbound_rival_confidence: float | None = Field(None, gt=0.0, lt=1.0)
    #: Multiple-hypothesis association (slam/hypotheses.py): keep up to this many branches
    #: (full filter copies), each scan's joint pairings scored by their innovation likelihood;
    #: None: off (the single-hypothesis path above).
    hypotheses: int | None = Field(None, ge=1)
    #: A decision this many steps old is committed (N-scan pruning).
    hypothesis_scans: int = Field(5, ge=1)
    #: Branches whose log-likelihood is below the best's by more than this are dropped.
    hypothesis_log_ratio: float = Field(9.2, gt=0.0)
    #: χ²(2) gate (confidence) of the pairings a branch considers.
    hypothesis_confidence: float = Field(0.99, gt=0.0, lt=1.0)
    #: Density of new landmarks and of clutter in range-bearing space (per m·rad): a sighting
    #: scored as new / clutter scores this instead of its pairing likelihood (clutter None:
    #: every sighting is of a landmark).
    hypothesis_new_landmark_density: float = Field(0.05, gt=0.0)
    hypothesis_clutter_density: float | None = Field(None, gt=0.0)
    #: Probability that a confirmed point within the view (range, field of view centred
    #: ahead) is sighted at a point scan: each pairing scores log P_D, each point in view that
    #: no sighting took log(1 − P_D) (None: detections not scored).
    hypothesis_detection_probability: float | None = Field(None, gt=0.0, lt=1.0)
    hypothesis_view_range_m: float = Field(8.0, gt=0.0)
    hypothesis_view_fov_deg: float = Field(360.0, gt=0.0, le=360.0)


class EkfConfig(Settings):
    """Where the filter evaluates its measurement Jacobians.

    ``standard``: at the current estimate. ``fej``: the first-estimates Jacobian EKF (Huang,
    Mourikis & Roumeliotis 2008, 2010): every feature Jacobian at the feature's first estimate
    (its value when it entered the state), every robot Jacobian of a step — the scan's update,
    confirmations, revisits, augmentation — at the step's propagated pose x̂_{k|k−1}, and the
    prediction's J1⊕ at the propagated poses of two consecutive steps, so that the linearized
    system keeps the unobservable directions of the true one (global translation and
    rotation) and the filter does not gain spurious information about them: the cure for the
    overconfidence of the standard EKF in long runs (docs/theory.md §12). ``oc``: the
    observability-constrained EKF of the same paper: propagation and augmentation as ``fej``,
    but each measurement Jacobian is the one at the current estimate projected onto the
    constraint H N = 0 (the nearest that keeps the unobservable directions N), so a poor
    first estimate does not distort it. ``oc_robot``: the feature Jacobian at the current
    estimate (robot at x̂_{k|k−1}), the robot's the one that H N = 0 then fixes,
    H_r = −H_f N_f N_r⁻¹ (a line's lever arm stays right; the first estimate's error goes to
    the heading column of its ρ row). Innovations and noise Jacobians always use the
    current estimate.
    """

    jacobians: Literal["standard", "fej", "oc", "oc_robot"] = "standard"
    #: Not ``standard``: a feature's linearization point follows its estimate through its first
    #: this many updates (a tentative line's confirming update is its first), then stays fixed
    #: there. 0: the estimate at augmentation (the first sighting).
    first_estimate_updates: int = Field(0, ge=0)
    #: Where association's S (and so D² and every gate) is linearized: ``same`` as the update,
    #: or ``current`` — at the current estimate, the innovation's own linearization, while
    #: the update keeps ``jacobians``. Not for ``standard`` (the same there).
    gate_jacobians: Literal["same", "current"] = "same"
    #: Not ``standard``: ... and through every update while its φ's σ exceeds this (degrees), so
    #: that the fixed point's error is small (its Jacobian's lever error is |Δφ|·|ρ − ρ_robot|).
    first_estimate_sigma_deg: float | None = Field(None, gt=0.0, le=180.0)
    #: ... and (lines) while σφ·|ρ − ρ_robot| at the update exceeds this (m): the lever arm
    #: error a 1σ error of the fixed point would give at the robot's distance from the origin.
    first_estimate_lever_m: float | None = Field(None, gt=0.0)
    #: Not ``standard``: a line whose estimate turned more than this (degrees) away from its first
    #: estimate takes its estimate as its new first estimate (re-anchoring). None: never.
    reanchor_deg: float | None = Field(None, gt=0.0)
    #: ... or whose Jacobian's lever arm error |Δφ|·|ρ − ρ_robot| (m) at the robot's pose
    #: exceeds this.
    reanchor_lever_m: float | None = Field(None, gt=0.0)
    #: Lines in an anchored chart (ρ_a, φ), ρ_a = ρ − a·n(φ), a the robot's position when the
    #: line entered the state (slam/state.py ``anchor_correction``): the φ Jacobian's lever arm
    #: is the robot's distance from the anchor, not from the world origin, so the filter no
    #: longer depends on where the origin lies. The map is still read and written as global
    #: (ρ, φ).
    line_anchors: bool = False


class OutputConfig(Settings):
    plots: bool = True


class EvaluationConfig(Settings):
    """What a run is compared with (recorded so that a run's config.yaml repeats it)."""

    #: Reference trajectory (TUM) for the SE(2)-aligned ATE.
    reference: str | None = None
    #: Kümmerle et al. relations file.
    relations: str | None = None
    #: Largest stamp difference when matching poses to the reference or relations (s).
    t_max_diff_s: float = Field(5e-4, ge=0.0)


class Config(Settings):
    """Everything a run needs. ``Config()`` runs SLAM on the built-in simulated world."""

    stage: Stage = "slam"
    motion: MotionConfig = MotionConfig()
    association: AssociationConfig = AssociationConfig()
    map: MapConfig = MapConfig()
    extraction: LineExtractionParams = LineExtractionParams()
    source: SourceOptions = SourceOptions()
    sim: SimConfig = SimConfig()
    output: OutputConfig = OutputConfig()
    evaluation: EvaluationConfig = EvaluationConfig()
    ekf: EkfConfig = EkfConfig()
    points: PointsConfig = PointsConfig()
    frontend: Literal["auto", "lines", "scan"] = "auto"

    @model_validator(mode="after")
    def _gates_are_nested(self) -> Config:
        a = self.association
        if a.new_feature_confidence < a.confidence:
            raise ValueError("association.new_feature_confidence must be ≥ association.confidence")
        p = self.points
        conf = a.confidence if p.confidence is None else p.confidence
        wide = (
            a.new_feature_confidence
            if p.new_landmark_confidence is None
            else p.new_landmark_confidence
        )
        if wide < conf:
            raise ValueError("points.new_landmark_confidence must be ≥ points.confidence")
        return self


def merge_overrides(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """Nested dicts merged key by key; ``extra`` wins."""
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = merge_overrides(out[key], value)
        else:
            out[key] = value
    return out


def set_dotted(tree: dict[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    """Set ``section.key`` (any depth) in a nested dict; returns the dict."""
    node = tree
    *parents, leaf = dotted.split(".")
    for key in parents:
        node = node.setdefault(key, {})
    node[leaf] = value
    return tree


def _first_line(err: BaseException) -> str:
    lines = str(err).splitlines()
    return (lines[0] if lines else type(err).__name__)[:200]


def _require_config_file(path: Path) -> None:
    """A regular file (a FIFO or /dev/zero would be read forever)."""
    import stat

    try:
        mode = path.stat().st_mode
    except OSError as err:
        raise ConfigError(f"{path}: cannot read config: {err.strerror or err}") from err
    if not stat.S_ISREG(mode):
        raise ConfigError(f"{path}: the config is not a regular file (a folder, FIFO or device)")


def _known_keys(loc: tuple[Any, ...]) -> list[str]:
    """The field names of the config section at ``loc`` (the parent of an unknown key)."""
    model: Any = Config
    for part in loc:
        field = getattr(model, "model_fields", {}).get(part)
        if field is None:
            return []
        model = field.annotation
        args = getattr(model, "__args__", None)  # Optional[Section]
        if args:
            model = next((a for a in args if hasattr(a, "model_fields")), model)
    return list(getattr(model, "model_fields", {}))


def _describe(err: ValidationError, origin: str) -> str:
    import difflib

    first = err.errors()[0]
    where = ".".join(str(p) for p in first["loc"]) or "config"
    more = f" (and {err.error_count() - 1} more)" if err.error_count() > 1 else ""
    message = first["msg"]
    if first["type"] == "extra_forbidden":
        *parent, key = first["loc"]
        known = _known_keys(tuple(parent))
        close = difflib.get_close_matches(str(key), known, n=1, cutoff=0.5)
        section = ".".join(str(p) for p in parent) or "the config"
        message = "unknown key" + (f", did you mean {close[0]!r}?" if close else "")
        if known:
            message += f" (keys of {section}: {', '.join(known)})"
    return f"{origin}: {where}: {message}{more}"


def load_config(
    path: Path | None = None,
    overrides: dict[str, Any] | None = None,
    base: dict[str, Any] | None = None,
) -> Config:
    """Config from defaults ← ``base`` (e.g. a source's recommendations) ← YAML file ← overrides.

    Raises ConfigError with one line naming the file and the offending key.
    """
    data: dict[str, Any] = dict(base or {})
    origin = "config"
    if path is not None:
        origin = str(path)
        _require_config_file(Path(path))
        try:
            loaded = yaml.safe_load(Path(path).read_text()) or {}
        except OSError as err:
            raise ConfigError(f"{path}: cannot read config: {err.strerror}") from err
        except UnicodeDecodeError as err:
            raise ConfigError(f"{path}: not a text (YAML) file") from err
        except yaml.YAMLError as err:
            raise ConfigError(f"{path}: not valid YAML: {_first_line(err)}") from err
        except (ValueError, TypeError, OverflowError) as err:  # PyYAML constructors: !!int 3.5
            raise ConfigError(f"{path}: not valid YAML: {_first_line(err)}") from err
        except RecursionError as err:
            raise ConfigError(f"{path}: not valid YAML: nested too deeply") from err
        if not isinstance(loaded, dict):
            raise ConfigError(f"{path}: a config file must hold a mapping of sections")
        data = merge_overrides(data, loaded)
    if overrides:
        data = merge_overrides(data, overrides)
        origin = origin if path is not None else "option"
    try:
        return Config.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_describe(err, origin)) from err
    except RecursionError as err:
        raise ConfigError(f"{origin}: nested too deeply") from err


def dump_config(config: Config) -> str:
    """The effective config as YAML (what `lineslam config` prints and runs store)."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
