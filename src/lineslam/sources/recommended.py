"""Per-source-kind defaults that differ from the simulator's: they sit under the user's config.

The filter's default odometry noise (0.025 m, 2° per step) is the simulated world's. Real logs
step at the scan rate with very different distances per step, so their noise grows with the
distance and rotation travelled instead (issue: "noise scaled by distance and rotation").
Laser logs (CARMEN, bags) use ICP against a local map of the last scans as the motion input
(with its covariance calibrated against the references), a wall model error on every line and
the revisit search; the measurements that chose them over the
development buildings are next to each value (benchmarks/buildings.py prints the whole table).
The ROS node's ``rosbag`` profile is this same entry.

MRCLAM (UTIAS, dataset 6, against Vicon): the odometry is the commanded (v, ω) at ≈ 67 Hz,
accumulated between the measurement instants (median 0.24 s, 1.7 cm, 0.4° apart). The noise
model (_MRCLAM_NOISE below, issue 14) was calibrated on robots 1–3 and checked on robots 4–5:
the commands delayed 0.25 s and scaled (the robots move and turn ~6% less than commanded),
a random-walk heading noise per radian turned, propagated increment by increment, the range σ
growing with the range, and the sightings' errors correlated in time (a burst of sightings of
one landmark is worth a few, not dozens). With ids the pose ANEES goes from 9–52 to 2.7–10 and
the ATE drops on all five robots. Runs without ids use the same noise model (since session 6,
with the re-localization's turn bound re-set for it). Association is unknown by default
(``--known-association`` uses the barcodes, rejecting gross outliers).

Victoria Park (GTSAM's preprocessed file): association is known in that file (the landmark ids
are the tree identities, and the 0.63 m σ of each sighting makes nearest neighbour among
closely spaced trees hopeless: 457 features for 151 trees), and the increments carry their own
covariance (mean normalized NIS 0.93 with it). No outlier gate there: after the long loops
correct pairings have large D², and rejecting them lets the filter drift away.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

_REAL_ODOMETRY: dict[str, Any] = {
    "motion": {
        "sigma_xy_m": 0.005,
        "sigma_theta_deg": 0.2,
        "xy_per_m": 0.05,
        "theta_per_rad_deg": 5.0,
        "theta_per_m_deg": 1.0,
        # Scan matching seeded (and weakly regularized) by that odometry: on Intel it takes the
        # motion input's relation error from 3.3 m / 17° to 0.18 m / 0.6° (lineslam.frontend.icp).
        "model": "icp",
        "icp": {
            # ICP against a local map of the scans along the last 5 m of path (frontend/
            # local_map.py), not the previous scan alone: the motion input's dead-reckoning
            # ATE (m), scan-to-scan → local map (this whole default): Belgioioso 1.47 → 0.35,
            # CSAIL 0.87 → 0.55, Örebro 1.24 → 0.23, Infinite Corridor 32.5 → 3.49, Freiburg
            # campus 24.3 → 6.33, Intel relation error 0.182 → 0.159 m. On Intel (180 beams,
            # 22° a step) the window length matters: 4 / 5 / 6 / 8 m give a dead-reckoning
            # relation error of 0.30 / 0.16 / 0.33 / 0.42 m and SLAM 0.039 / 0.032 / 0.083 /
            # 0.41 m, and SLAM's aligned ATE against GMapping is 0.60 m (0.18 m scan-to-scan).
            # Over all six buildings only 5 m beats the old default everywhere: SLAM at 4 m
            # loses CSAIL (0.65), at 6 m Örebro (0.43) and Intel (0.083); Freiburg campus
            # (1.5–1.75) and the Infinite Corridor (4.4–7.9) gain at every window.
            # Scan-to-map VGICP (model "scan_to_map")
            # is as good on the dense Radish scans (0.39, 0.35, 0.27 m on the first three) but
            # fails on Intel (relation error 1.65 m): seeded by Intel's wheel odometry (median
            # 2.6°, up to 10° off per step) it stays in the seed's basin (about a voxel), and
            # even seeded by ICP its steps on 180-beam scans are worse than ICP's (median
            # 0.029 m / 0.38° against 0.023 m / 0.33°). 10 m windows were worse (CSAIL 2.6 m).
            "local_map_m": 5.0,
            # A match that turns more than 20× the median recent |Δθ|/σθ away from the
            # odometry is a wrong match (CSAIL has three, 10–20° off, against drift odometry
            # always within 0.8σ); the scale is the log's own, since Intel's wheel odometry is
            # off by up to 14σ where ICP is right (a fixed χ² gate at 16.3 took Intel's
            # relation error to 3.4 m; a ratio of 10 to 1.3 m). CSAIL SLAM 0.76 → 0.43 m.
            "odometry_outlier_ratio": 20.0,
            # The covariance calibrated against the references (branch calib, benchmarks/
            # motion_calibration.py): 39 · (n/200) · H⁻¹, no floor. With the local map, SLAM
            # ATE (m) against the Hessian covariance × 4 (× 10): Belgioioso 0.127 (0.121) →
            # 0.118, CSAIL 0.425 (0.325) → 0.278, Örebro 0.257 (0.178) → 0.188, Intel
            # relation error 0.0335 (0.0337) → 0.0317, Freiburg campus 1.40 (1.22) → 1.60,
            # Infinite Corridor 6.91 (5.39) → 6.35; the share of steps inside the 99% bound
            # rises everywhere (Belgioioso 0.09 → 0.61, CSAIL 0.09 → 0.80, Örebro 0.02 → 0.56).
            # A less cautious 20 (issue 11, with fusion on; branch tune) lets ICP's heading
            # outweigh the line updates at corners: Freiburg campus 1.56 → 0.82 m, Belgioioso
            # 0.118 → 0.100, Intel relation error 0.0315 → 0.0277 m, Infinite Corridor 5.95 →
            # 5.74, but Freiburg 079 0.36 → 1.77 and fewer steps inside the 99% bound
            # (Belgioioso 0.61 → 0.28, Örebro 0.43 → 0.26): not taken, the calibrated value stays.
            # The 39 was fitted on scan-to-scan ICP; the same held-out fit on the local-map
            # matcher's own recordings gives 15–19, because its errors do not add up like
            # independent steps (lag-1 correlation of increment errors −0.22…−0.34; over 64 steps
            # the accumulated heading error is 0.24–0.41× the modelled σ), while per step 39
            # matches the error (σθ ratio 0.85–1.10). Over windows the filter therefore trusts
            # ICP less than it could. Scale 17 is not taken either (Intel's relation error
            # 0.0557 m, NEES shares down: Belgioioso 0.61 → 0.22); 28 gives Freiburg campus
            # 0.81 m and Intel 0.0309 m but the Infinite Corridor 6.80 m (issue 11,
            # benchmarks/motion_calibration.py on the local-map matcher's recordings).
            # Modelling that correlation instead (motion.match_error_share: a share of Q is the
            # match's white error, common to the instant's observations; docs/theory.md §13)
            # keeps the motion input consistent but not SLAM: at 0.3 / 0.5 the NEES shares
            # stay or fall, the Infinite Corridor goes to 3.67 / 5.44 m and Freiburg 079 loses
            # its loop (1.60 / 1.18 m), though Freiburg campus gains (0.77 / 0.80 m). Left off.
            "covariance_scale": 39.0,
            "correspondence_exponent": 1.0,
            "min_sigma_xy_m": 0.0,
            "min_sigma_theta_deg": 0.0,
        },
        # Gross-failure recovery (frontend/icp_failure.py, issue 11): a match that turned ≥ 3°
        # away from its odometry seed (or failed) is tried again from the seed turned by ±10°,
        # and a result in another basin (≥ 2° from the first) with ≥ 0.05 more of its points
        # within 5 cm of a wall (and ≥ 0.4 in all) replaces it. Over the seven development
        # logs this changes one match: Freiburg campus step 207, where the odometry-seeded
        # match turns 4.6° too far (confirmed against the scans at the reference poses) at
        # 0.43 of its points on a wall, against 0.57 from the −10° seed. SLAM ATE Freiburg
        # campus 1.56 → 1.05 m (NEES inside 99% 0.17 → 0.21); the six others identical
        # (Intel relation error 0.0315 m). Measured and not taken: trying the seeds whenever
        # the share is below 0.6 (Infinite Corridor 5.95 → 9.97 m from one better match at step
        # 1576, Freiburg 079 0.36 → 0.63), without the 2° basin rule (Freiburg 079 0.58 m),
        # and the covariance × (0.6 / overlap)² at low overlap (Belgioioso 0.118 → 0.31 m).
        # The turn trigger is for matches with under 0.6 of their points on a wall: Intel's
        # wheel odometry is often 3° off, so 372 of its 909 matches turned that far and were
        # tried again (ICP CPU 0.9 → 2.1 s) though none lost; 59 have a share under 0.6. Over the
        # seven logs the only winners (Freiburg campus: a first match at 0.43, and one that had
        # failed) stay triggered, so every result is unchanged.
        "icp_recovery": {
            "reseed_deg": [-10.0, 10.0],
            "reseed_below_share": 0.0,
            "reseed_turned_deg": 3.0,
            "reseed_turned_below_share": 0.6,
            "other_basin_deg": 2.0,
            "score_margin": 0.05,
            "min_winner_share": 0.4,
        },
    },
    # Real scans hold clutter (people, chairs, glass): a line must be seen three times before it
    # enters the map, and lines predicted in view but missed three times in a row are deleted.
    # On Intel this takes the map from 811 to 254 features at the same relation error.
    # Not deleting walls unseen for 50 steps (map.keep_unseen_after_steps, issue 11) was measured
    # and not taken: on Freiburg campus the return at step ~710 (2.3 m along-track error at σ
    # 0.25 m) deletes 22 walls mapped at steps 0–48, the ones that would close the loop, but
    # keeping them alone gives SLAM ATE Freiburg campus 1.05 → 1.30 m, Infinite Corridor 5.95 →
    # 6.31, Freiburg 079 0.362 → 0.319, Intel relation error 0.0315 → 0.0301 m, the others equal.
    # With the revisit search's pose σ 1.0 m (0.75 m) on top, Freiburg campus closes its loop
    # (0.77 m, NEES inside 99% 0.21 → 0.48; 0.90 m) but Freiburg 079 gets false closures (8.3 m;
    # 1.88 m) and the Infinite Corridor 9.5 m (6.31 m).
    "map": {"min_observations": 3, "max_misses": 3},
    # Walls are not perfect planes and SICK ranges are quantized: 4 cm per beam, not 2 cm,
    # makes the fitted line covariances match the innovations (median NIS/dof ≈ 1).
    # The end-beam trim (extraction.end_trim_sigmas 3: an end beam > 3σ of the scan's own scatter
    # off the line through the other beams is dropped; a short line that cannot lose it keeps it
    # with its pull added to the covariance; issue 11, session 7) was measured and not taken. In
    # simulation it removes the corner beams behind the wrong pairings (benchmarks/large_world.py,
    # lines extracted from scans, 8 seeds, anchored chart: wrong pairings 256 → 2, least NEES
    # share 0.837 → 0.889). On these logs 11–25% of lines lose an end beam (the scans' own beam σ
    # is 14–24 mm against 4 cm here). SLAM ATE m / NEES share (+ref) at 0.95, this default →
    # trim: Belgioioso 0.126 / 0.84 → 0.167 / 0.84, CSAIL 0.268 / 0.88 → 0.299 / 0.85, Freiburg
    # campus 0.994 / 0.25 → 1.15 / 0.46, Infinite Corridor 2.24 / 0.15 → 1.76 / 0.13 (duplicates
    # by the reference 7.3 → 4.7%), Örebro 0.224 / 0.65 → 0.221 / 0.73, Intel relation error
    # 0.0315 → 0.0347 m, Freiburg 079 0.201 / 0.66 → 0.347 / 0.51. At the five gates 0.94 …
    # 0.96: the corridor ≤ 3 m at three (this default: one), Freiburg campus ≤ 1 m at two (two),
    # but Freiburg 079 over 0.3 m at four (one): at 0.94 / 0.945 it loses its loop (1.99 / 2.13
    # m) at step 1313, the motion input's 11° heading failure that the anchored chart does not
    # survive either. Variants (short lines that cannot lose the beam dropped, or kept as they
    # are, k 4 or 5, the trimmed ends kept in the extents, anchors on top) move single buildings
    # both ways and none keeps every bound (/work/coord/s7/corners).
    "extraction": {"range_sigma_m": 0.04},
    # Real lines have outliers the simulator's do not: the tighter 95% gate (Intel: relation
    # error 0.039 m at 0.95, 0.060 m at 0.999).
    # Wall model error 2 cm / 0.5° on every observed line, and the revisit search (slam/
    # revisit.py): chosen on six development buildings (issue 11, benchmarks/buildings.py),
    # SLAM ATE in m, before → after: Belgioioso 0.106 → 0.121, CSAIL 0.78 → 0.45, Örebro
    # 1.26 → 0.40, Infinite Corridor 19.4 → 16.8, Freiburg campus 1.03 → 3.06, Intel relation
    # error 0.057 → 0.046 m. The Freiburg campus regression was the model error's turn being
    # about the line's foot point: a façade seen 30 m along its line then moves by 26 cm.
    # Turning it about the observed segment's middle (association.line_model_error_about,
    # the default) gives Freiburg campus 3.06 → 1.74 m with scan-to-scan ICP (Belgioioso 0.115,
    # Örebro 0.41, Intel 0.0467, but CSAIL 0.89); with the local-map ICP above 1.74 → 1.40 m
    # (Belgioioso 0.133 → 0.127, CSAIL 0.83 → 0.76, Örebro 0.269 → 0.257, Intel relation error
    # 0.0402 → 0.0335 m). The revisit search changes nothing on the Infinite Corridor now.
    "association": {
        "confidence": 0.95,
        "line_sigma_rho_m": 0.02,
        "line_sigma_phi_deg": 0.5,
        # A φ error growing as the segment shortens (association.line_unevenness_m δ: (δ/L)²
        # on top, issue 11) was measured and not taken. δ 2 cm with 0.3° here: Infinite
        # Corridor 5.95 → 2.99 m, Freiburg campus 1.56 → 0.92, Örebro 0.224 → 0.210, Intel
        # relation error 0.0315 → 0.0356 m (aligned ATE 0.605 → 0.093), Freiburg 079 0.362 →
        # 0.320, but CSAIL 0.279 → 0.371, Belgioioso 0.118 → 0.128 and the corridor's
        # duplicates 5.5 → 7.0%. Nearby values lose the corridor again (δ 1.5 cm: 6.67 m; δ 2 cm
        # with 0.5°: 3.15 m but Belgioioso 0.288), and the loop's heading drift (−6…−9°) is the
        # same in every variant: the corridor's gain is a closure that happens to succeed. The
        # sightings against the reference poses do not show a δ/L error either (the fit's own
        # covariance covers short segments).
        # Repeated sightings' correlated wall error (association.line_repeat_correlation ρ: a
        # line also updated at the previous step gets its model error × (1+ρ)/(1−ρ), the AR(1)
        # effective sample size; slam/repeats.py) was measured and not taken. Against the
        # reference poses one line's φ errors at consecutive sightings (segments ≥ 1 m)
        # correlate by 0.24–0.40 in the Infinite Corridor, 0.40–0.59 in CSAIL, 0.07–0.35 in
        # Belgioioso once the part shared by all lines of a scan (the reference's own pose
        # error, 0–0.18) is taken out, and fall to ~0 beyond 2.5 m of travel. ρ 0.3 (0.4):
        # Infinite Corridor 5.95 → 6.04 (5.65) m, Belgioioso 0.118 → 0.290 (0.291), CSAIL 0.279
        # → 0.267 (0.266), Örebro 0.224 → 0.216 (0.265), Freiburg campus 1.56 → 1.24 (0.673),
        # Intel relation error 0.0315 → 0.0266 (0.0284) m, Freiburg 079 0.362 → 0.302 (1.92).
        # Only ρ ≥ 0.8, more than measured, closes the corridor (2.87 m, duplicates 9%), and
        # decaying ρ with the distance moved (line_repeat_length_m 1.5 m) does not (6.69 m).
        "revisit": True,
        # Each revisit hypothesis is verified on the scan before it is applied (slam/revisit.py
        # verify_revisit, issue 11): at the pose it implies, the scan's unmatched segments must lie
        # on confirmed walls (endpoints within 10 cm, within 1.5 m of the mapped extent) for 2 m
        # more of segment than at the current pose. Unverified, Freiburg 079's closures paired three
        # 0.3–0.5 m segments of clutter with old walls and ping-ponged (13 of 23 away from the
        # reference), and Intel's step 764 moved SLAM 0.84 m off it; verified, every applied closure
        # moved toward the reference (4 applied, 25 rejected; some of the rejected ones would have
        # helped: the pose they imply is closer). SLAM ATE m, before → after at gates 0.94 / 0.945 /
        # 0.95 / 0.955 / 0.96 (benchmarks/buildings.py --reference-sigma 0.02,0.3): Intel 0.47 →
        # 0.21, 0.57 → 0.22, 0.58 → 0.22, 0.61 → 0.50, 0.49 → 0.48 (relation error within ±0.0005 m:
        # 0.0314 → 0.0315 at 0.95); Freiburg 079 0.56 → 0.23, 0.96 → 0.31, 0.22 → 0.20, 0.19 → 0.18,
        # 1.73 → 0.27 (RPE10 at 0.95: 0.262 m / 3.5° → 0.160 m / 1.7°); CSAIL keeps its loop at
        # every gate (0.268 at 0.95, equal); Infinite Corridor equal but 3.43 → 4.29 at 0.94 (one
        # closure of 1.1 m support rejected, which cut a 7.5 m error by 1.1 m) and 5.93 → 4.07 at
        # 0.96; Belgioioso, Örebro, Freiburg campus equal (Belgioioso 0.33 → 0.32 at 0.96). With a
        # 0.5 m gap, gain 1 m lets false closures through (Intel 0.60, Freiburg 079 1.10 at 0.95)
        # and 2.5 m loses CSAIL's loop; the 0.5 m gap itself loses it at gate 0.96 (a wall seen 1.03
        # m past its mapped extent). Counting the whole scan instead of its unmatched segments
        # rejects CSAIL's true closure: its other segments lie on the recent, drifted map.
        # The gain's window with the 1.5 m gap (gate 0.95; CSAIL / Intel / Freiburg 079 ATE m):
        # 1.5 m lets Intel's false closures through (their gains 1.52 and 1.57 m: 0.268 / 0.601 /
        # 0.348); 2.0: 0.268 / 0.215 / 0.201; 2.5: 0.268 / 0.215 / 0.212; 3.0 and 4.0: 0.268 /
        # 0.225 / 0.213; CSAIL's true closures gain 4.8 and 9.2 m. 2.0 is the best measured,
        # 0.43 m above the largest false gain seen: a closer call than the middle of the window.
        "revisit_verify_gain_m": 2.0,
        # Duplicate walls fused (slam/fuse.py): every 10 steps and after a revisit closure, two
        # confirmed lines whose difference is jointly compatible at 99% under the full
        # covariance and whose extents lie within 0.5 m become one. Over the seven development
        # logs with this whole default, fusion off → on: duplicate walls Belgioioso 2.5 → 1.3%,
        # CSAIL 3.7 → 2.4%, Freiburg campus 5.8 → 2.9%, Infinite Corridor 9.1 → 5.5%, Örebro
        # 5.0 → 1.8%, Intel 0.9 → 0.5%, Freiburg 079 0.2 → 0%; SLAM ATE (m) 0.118 → 0.118,
        # 0.278 → 0.279, 1.60 → 1.56, 6.35 → 5.95, 0.188 → 0.224, Intel relation error 0.0317 →
        # 0.0315 m, Freiburg 079 0.167 → 0.362. Freiburg 079 swings with any change of the
        # fusion (0.999 gate: 2.08 m, every 20 steps: 1.67, 0.2 m gap: 0.23), the others do not
        # (the 0.999 gate: Freiburg campus 2.67 m, Intel 0.038 m). A σ floor on the gate fuses
        # distinct walls (Infinite Corridor 83 m; 3 cm / 0.3° with FEJ: 38–85 m, Freiburg campus
        # 6–9 m, at each of five gates 0.94 … 0.96).
        # Measured at the five gates 0.94 … 0.96 and not taken (issue 11, session 5; the
        # development logs' SLAM ATE medians, this default → the option):
        # - association.contested_lines (a sighting inside the gates of two lines the map tells
        #   apart is withheld, slam/contested.py): Belgioioso 0.125 → 0.122 (its 0.96 member
        #   0.33 → 0.136), Freiburg campus 1.24 → 0.97, but Infinite Corridor 3.43 → 3.62 (4.73
        #   at 0.95), Freiburg 079 0.555 → 0.789, Örebro 0.224 → 0.228 (above its motion input's
        #   0.227). With a margin of 2 on D² (contested_margin) every gain is lost.
        # - map.tentative_new_gate (no second tentative copy inside a tentative's new-feature
        #   gate): Freiburg campus 1.24 → 0.718 (duplicates 4.3 → 2.4%), CSAIL 0.271 → 0.257, but
        #   Infinite Corridor 3.43 → 7.14 and Freiburg 079 0.555 → 1.52.
        # - Both together: Freiburg campus 0.688 (≤ 1 m at four gates), Belgioioso ≤ 0.15 at all
        #   five, but Infinite Corridor 5.0, CSAIL 0.775 at 0.94, Örebro 0.227 (its motion input's).
        # - map.recheck_new_after_update (a sighting called new is checked again after the
        #   scan's update): Freiburg campus 1.24 → 1.26, Infinite Corridor 3.43 → 3.81.
        # None brings the Infinite Corridor's duplicates under 5%: 20 of the 37 pairs the metric
        # counts there are parallel walls 1–4.5 m apart, 8–250σ apart under the joint covariance
        # (the metric uses the marginals, σρ 1–2 m there; /work/coord/s5/dups).
        # Counted by the reference instead (benchmarks/buildings.py "dup ref": each line's own
        # sightings placed by the reference poses; session 6, /work/coord/s6/dups), 3 of those 37
        # are one wall, and the map holds 49 real copies (7.3%; 10.2–12.5% at the other gates,
        # Freiburg campus 6.0–9.6%, the other five ≤ 2.1%): 44 made > 100 steps after their twin,
        # a median 2.06 m from it in the map — returns not recognized, out of reach of the fusion.
        # Measured at the five gates and not taken (SLAM ATE m, Freiburg campus / Infinite
        # Corridor / Freiburg 079): fuse_confidence 0.9999: 0.847–1.44 / 1.94–5.53; revisit
        # search σxy 1.0 m: unchanged / 2.26–7.8 / 1.07 at 0.94; 3.0 m: unchanged / 3.78–15.9 /
        # 0.775–3.81; with map.keep_unseen_after_steps 50 and σxy 1.0 m: 1.3–3.31 / 2.75–4.57 /
        # 0.212–1.66 (Freiburg campus's copies 9.6 → 13.0% at 0.95); revisit_min_pairs 2:
        # 1.06–1.56 (1.08 at 0.95) / 2.85–4.75 (4.75 at 0.95) / 0.116–0.21, with
        # revisit_verify_gain_m 3.0 on top: same / 2.24–4.68 / 0.195–0.302.
        "fuse": True,
    },
    # The first-estimates Jacobian EKF (Huang, Mourikis & Roumeliotis 2010; docs/theory.md
    # §12), with each line's linearization point following its estimate until σφ ≤ 0.5°
    # (a first sighting's φ error times the robot's distance from the origin is the lever
    # arm's error). SLAM ATE (m), standard → this, at this default: Belgioioso 0.118 → 0.126,
    # CSAIL 0.279 → 0.268, Freiburg campus 1.05 → 0.994, Infinite Corridor 5.95 → 2.24,
    # Örebro 0.224 → 0.224, Intel relation error 0.0315 → 0.0314 m, Freiburg 079 0.362 →
    # 0.219. Single runs swing with one closure, so both ran at five gates (0.94 … 0.96):
    # the Infinite Corridor is better at all five (median 6.75 → 3.43), Freiburg 079 at three
    # (median 0.304 → 0.555: two members lose the loop, standard's one), Freiburg campus
    # within ±0.17 m both ways (over 1 m at three gates with either), the rest within 0.01 m.
    # Not taken: complete FEJ with the first sighting as the point (Belgioioso 0.314, four of
    # five members; Infinite Corridor duplicates 12%), oc / oc_robot (Örebro 0.232 above its
    # motion input's 0.227; Infinite Corridor duplicates 8.7%), re-anchoring by angle or lever,
    # gating at the current estimate (Infinite Corridor 17.5 m). The pose NEES share stays
    # under 0.9 with every variant: the heading's overconfidence is mostly the error model's,
    # not the linearization's.
    # The anchored line chart (ekf.line_anchors, docs/theory.md §14; issue 11, session 6) was
    # measured and not taken. It makes the estimator consistent at building scale on a
    # simulated 60 × 24 m (150 × 60 m) ring corridor: NEES share 0.79 → 0.99 (0.21 → 0.98,
    # benchmarks/large_world.py), and frame-independent. On these logs at gates 0.945 / 0.95 /
    # 0.955 (SLAM ATE m; this default at 0.95): Belgioioso 0.153 / 0.153 / 0.146 (0.126),
    # CSAIL 0.338 / 0.260 / 0.259 (0.268), Freiburg campus 0.79 / 0.51 / 0.40 (0.994),
    # Infinite Corridor 3.51 / 3.22 / 3.94 (2.24), Örebro 0.222 / 0.214 / 0.295 (0.224),
    # Intel relation error 0.0305 / 0.0315 / 0.0327 (0.0315), Freiburg 079 1.07 / 1.00 / 1.83
    # (0.201: it loses its loop after an 11° heading failure of the motion input at step 1313
    # that this default recovers); duplicates Infinite Corridor 5.7 → 1.3–2.9%, Freiburg campus
    # 4.3 → 0.4%. The NEES share does not rise (0.02–0.82 at 0.95): the real data's model
    # errors remain and the anchored filter is more confident. With first_estimate_sigma_deg
    # None as well: Belgioioso 0.075 / 0.075 / 0.071 m (NEES share 0.85 / 0.85 / 0.91), CSAIL
    # 0.389 / 0.268 / 0.264 (0.70 / 0.91 / 0.90), but Infinite Corridor 2.87 / 12.4 / 5.5,
    # Örebro 0.277 at all three, Freiburg 079 1.24 / 1.30 / 0.362.
    # The motion input's heading check (motion.heading_check, frontend/heading_check.py; issue
    # 11, session 7) was measured and not taken. A match turning > 3σ unlike the odometry, with
    # the scans' long segments siding with the odometry, gets σθ² += the gap². It is what
    # Freiburg 079's anchored run lacked at steps 1312–1313 (ICP 9° and 11° off, its σθ 2–3°):
    # anchors + check, gates 0.94 / 0.945 / 0.95 / 0.955 / 0.96, Freiburg 079 SLAM ATE m 1.79 /
    # 1.07 / 1.00 / 1.83 / 3.19 → 0.483 / 0.136 / 0.132 / 0.152 / 0.896 (with when_lines_silent:
    # 0.213 / 0.398 / 0.261 / 0.193 / 0.227). The motion input is bit-identical on Belgioioso,
    # Örebro, Freiburg campus and the Infinite Corridor (the check never fires there; CSAIL: one
    # step), so the anchored corridor stays at 3.22 m and anchors stay opt-in. On this default
    # (gates as above, Freiburg 079): 0.227 / 0.307 / 0.201 / 0.176 / 0.271 → 0.475 / 0.307 /
    # 0.21 / 0.23 / 0.216 (lines silent: 0.359 / 0.219 / 0.167 / 0.161 / 0.28); Intel relation
    # error 0.0315 → 0.0318 (0.0313) m; CSAIL 0.268 → 0.268 (0.269). No gain that holds at
    # every gate. Most > 3° steps against the references are the references' own: at 38 of
    # Freiburg 079's 53 the scan lies on its local map better at ICP's heading than at the
    # reference's, at CSAIL's 11° steps (41, 42, 396) at 0.34–0.58 of its points against
    # 0.04–0.13 (/work/coord/s7/heading).
    "ekf": {"jacobians": "fej", "first_estimate_sigma_deg": 0.5},
}

# MRCLAM noise (issue 14, session 5): the model whose errors match the data, calibrated against
# Vicon on robots 1–3 of dataset 6 and checked on robots 4–5 (benchmarks/mrclam_odometry.py,
# mrclam_calibration.py). With ids, robots 1–5, ATE (m) / ANEES (3 dof, 3 is consistent),
# the motion noise above (earlier) → this: 0.292 / 10.7 → 0.179 / 3.7, 0.345 / 15.2 → 0.238 /
# 5.6, 0.371 / 14.0 → 0.158 / 2.7, 0.247 / 8.8 → 0.188 / 3.5, 0.431 / 51.7 → 0.276 / 10.3.
# Each piece alone does little or harm (with ids: the sensor σ alone takes robot 4 to 0.90 m,
# the calibrated odometry alone leaves ANEES at 6–40); together they hold
# (/work/coord/s5/points/known*.txt). Robot 5's remaining 10: its ranges are 3% short
# (a per-robot range scale the model does not hold).
_MRCLAM_NOISE: dict[str, Any] = {
    "source": {
        # The robots move and turn less than commanded, and drift: robots 1–3 (4–5) turn
        # 0.943 (0.947) × the commanded ω, −0.165 (−0.064) °/s, and move 0.94 (0.92) × the
        # commanded v, with the commands 0.25 s ahead of the Vicon motion.
        "mrclam_command_delay_s": 0.25,
        "mrclam_speed_scale": 0.941,
        "mrclam_turn_scale": 0.943,
        "mrclam_turn_bias_deg_s": -0.165,
        # Range σ grows with the range (robust σ 0.05 m at 1 m … 0.2 m at 4–5 m), bearing
        # 0.45–0.7° (68%); the median |z| of the residuals under these σ is 0.5–0.8.
        "mrclam_range_sigma_m": 0.01,
        "mrclam_range_sigma_per_m": 0.04,
        "mrclam_bearing_sigma_deg": 0.6,
    },
    # The turn's residual against Vicon (after the calibration above) is a random walk in the
    # rotation: 24.7 °²/rad and 4.1 °²/m by maximum likelihood on robots 1–3 (27.7 and 1.9 on
    # robots 4–5), whose z-RMS grows from 1.0 (1–5 s windows) to 1.27–1.36 (20–40 s); 40 °²/rad
    # covers the longer windows too (with ids, 25 / 60 °²/rad: ATE within 0.02 m, ANEES within
    # 0.7 of these on every robot). Position: 0.0025–0.0030 m² per m. Propagated increment by
    # increment (slam/motion.py), so a heading error in a 48 s gap without sightings reaches
    # the position (robot 2: 0.8 m off at σ 0.16 m when the whole gap was one Q).
    "motion": {
        "sigma_xy_m": 0.005,
        "sigma_theta_deg": 0.0,
        "xy_per_m": 0.0,
        "theta_per_rad_deg": 0.0,
        "theta_per_m_deg": 0.0,
        "xy_variance_per_m": 0.003,
        "theta_variance_per_rad_deg2": 40.0,
        "theta_variance_per_m_deg2": 2.0,
    },
    # A landmark's range residuals at consecutive sightings correlate by 0.97 at 0.15 s, 0.74
    # at 1.8 s, 0.5 at 15 s (bearing 0.6–0.67 up to 5 s): fit ρ₀ exp(−Δt/τ) on robots 1–3,
    # range 0.969 / 11 s, bearing 0.639 / 15.6 s (robots 4–5: 0.986 / 8 s, 0.643 / 16.6 s).
    # This is what made the pose overconfident: a burst of 40 sightings counted as 40.
    "points": {
        "repeat_range_correlation": 0.97,
        "repeat_range_time_s": 11.0,
        "repeat_bearing_correlation": 0.64,
        "repeat_bearing_time_s": 16.0,
    },
}

_MRCLAM: dict[str, Any] = {
    **_MRCLAM_NOISE,
    # With --known-association: drop the few sightings far outside their gate (misread
    # barcodes; 5 of robot 1's 1,519, 12 of robot 3's) — robot 3 diverges without this.
    "association": {"confidence": 0.95, "known_outlier_confidence": 0.9999},
}

_VICTORIA: dict[str, Any] = {
    "association": {"known": True},
}

# Victoria Park without ids (--set association.known=false): joint compatibility, a wide
# new-landmark gate and trees seen three times before they enter the map (466 → 326
# features, 114 → 102 m from the known-association run). Re-finding trees after a loop needs
# wider gates than the file's odometry covariance gives: source.victoria_odometry_sigma_scale
# 3 / 4 / 5 gives 165 / 136 / 101 features, 24 / 15 / 1.9 m, 13 / 7 / 4% wrong pairings
# (benchmarks/points.py). With ids the same scale makes the filter pessimistic (NIS/dof
# 0.93 → 0.29 / 0.24 at 3 / 4), so it applies to runs without ids only.
_VICTORIA_WITHOUT_IDS: dict[str, Any] = {
    "source": {"victoria_odometry_sigma_scale": 5.0},
    "points": {"method": "jcbb", "min_observations": 3, "new_landmark_confidence": 0.99999},
}

# MRCLAM without ids (the default there): joint compatibility with ties broken by the joint D²
# and only the pairings every best hypothesis shares; the new-landmark gate ignores points
# paired in the same scan; points tentative until seen 3 times, refined meanwhile; a scan's
# lone pairing not made under a heading σ above 6° nor when another mapped point is inside
# its 99% gate (a lone sighting cannot tell a tube from its neighbour 0.2 m away: 85–93% of
# them have it inside the pairing gate under a 2° heading σ, benchmarks/mrclam_separability.py).
# Dataset 6, robots 1–5 (benchmarks/points.py), ATE / wrong pairings, the default before →
# this: 0.21 → 0.45, 6.07 → 0.96, 1.01 → 0.83, 2.18 → 0.56, 0.95 → 0.39 m; 56 → 38, 58 → 59,
# 45 → 35, 61 → 32, 56 → 45%. Points settings only: runs with ids are unchanged. The issue's
# targets (≤ 10% wrong, ≤ 1.2× the known run's ATE) are not met.
# Then (session 3, helper points2): a point that two sightings of one scan fit, and no other
# point, stands between two tubes and is split into both (28–37% of scans see two tubes of one
# cluster together); and after a gap (heading σ > 10°) scans are held six at a time and decided
# jointly, the hypothesis applied only when no hypothesis disjoint from it comes within two
# pairings and, with fewer than three landmarks, only when it turns the robot by ≤ 10° (two
# tubes of a cluster fit another cluster under a 47° heading σ). ATE / wrong pairings (by
# majority), the row above → this: 0.45 → 0.46, 0.96 → 0.39, 0.83 → 0.42, 0.56 → 1.29,
# 0.39 → 0.19 m; 38 → 27, 59 → 18, 35 → 18, 32 → 28, 45 → 28% (27/25/26/26/26 → 12/13/9/4/9%).
# Fragile: a heading σ of 8° or 12°, a 15° turn, a margin of one pairing or windows of four
# scans each take one or two robots to 1.3–3× the ATE (/work/coord/s3/points2/).
# Then (helper points3): the turn bound grows to 0.4 × the heading σ when that is larger (robot
# 4 lost at σ 48–124° with a true heading error of 26–81°: a fixed 10° bound refused every
# correction for ~400 s). Robot 4 1.29 → 0.69 m, the others unchanged; 0.35 is the old
# result, 0.4–0.45 the same, 0.5 takes robot 3 to 0.81 m, 0.7 robot 1 to 3.9 m.
# Not adopted (session 4, helper mht): multiple-hypothesis association (points.hypotheses,
# slam/hypotheses.py). K = 8 / 16 branches, N = 5 / 10, handing σθ > 10° to the windows above:
# ATE 2.66/0.41/0.64/1.71/0.47 m and 2.71/0.45/0.69/0.92/0.41 m against 0.46/0.39/0.42/0.69/0.19
# here; wrong pairings 27-59%. Under the filter's own model the wrong hypotheses score higher
# than the barcodes' (robot 2: by 550 nats over the run), so more branches cannot find the true
# one (/work/coord/s4/mht/).
# Not adopted for runs without ids (session 5, helper points): the noise model above. Its
# association settings here were chosen on the earlier noise; with the new one (and the
# variants below) robots 1–5 do not improve as a whole, so runs without ids keep the earlier
# noise (0.15 m, 1° sightings; 0.5° per step, 8°/rad and 4°/m turn noise, 0.1 m/m; no
# calibration, no sighting correlation) and their results are unchanged. ATE (m) / wrong
# (by majority), the earlier noise → the new one with this section → … and
# new_landmark_confidence 0.999:
# 0.455 → 0.644 → 0.641, 0.387 → 0.443 → 0.425, 0.419 → 0.400 → 0.470, 0.690 → 0.430 → 0.385,
# 0.189 → 0.325 → 0.300; 27/18/18/27/28% (13/15/9/13/11) → 42/22/32/21/17% (20/6/3/9/11) →
# 31/17/30/16/7% (16/11/6/7/4). Fewer wrong pairings by majority on robots 2–5 and robot 5
# within both targets (1.09× its new known run, 7% wrong), but robots 1–3 lose ATE; the
# re-localization threshold still swings single robots 2–5× (6°: robot 3 0.17 m, robot 1 0.76;
# 12°: robot 5 1.44 m). Without the sighting correlation the new noise is worse everywhere
# (0.44/1.10/0.65/0.87/1.07 m). Tables: /work/coord/s5/points/sweep*.txt.
# Not adopted (session 5, helper tracks): short-term sighting tracks (points.track_sightings,
# slam/sighting_tracks.py: a tentative point counts only its own track's sightings, a tracked
# sighting pairs only with its track's point). With the noise above, ATE (m) / wrong (by
# majority): 0.692/0.793/0.188/0.782/0.327 m, 20/17/11/33/13% (12/14/7/12/7): robots 3 and 5
# within 1.2× their known runs and fewer wrong pairings on robots 1, 2, 3, 5 than this
# profile, but only robot 3 gains ATE on it (sum 2.78 vs 2.14 m; robot 1's 0.6 m comes after
# a gap without sightings, which tracks do not touch); with this profile's earlier noise,
# worse on every robot. 8.5% of the links join neighbouring tubes 0.18 m apart at ~4.4 m
# (robot 2), and each hands its track to the neighbour's point (/work/coord/s5/tracks/).
# Then (session 6, helper points): one noise model for both modes. What had made the measured
# noise worse without ids was the re-localization's turn bound, not the gates: the bound
# (10°, or 0.4 σθ) was set when the earlier noise let σθ reach ~47° after a gap (0.4 σ ≈
# 19°); the measured noise leaves σθ at ~13° after robot 1's 60–180 s gap, where the true
# correction is ~15° (heading error 16°), so every window that would have found it was
# refused and the robot stayed 11–16° off for minutes. With the bound at 15°, ATE (m) /
# wrong (by majority), the earlier noise → this: 0.455 → 0.349, 0.387 → 0.400, 0.419 →
# 0.331, 0.690 → 0.349, 0.189 → 0.320; 27/18/18/27/28% (13/15/9/13/11) → 32/21/33/29/15%
# (12/6/6/7/5): summed ATE 2.14 → 1.75 m, fewer wrong by majority on all five robots, more
# by the creator's label on robots 1–4 (features made from one tube that stand for its
# neighbour). Fragile: 12° takes robot 1 back to 0.64 m, 20° (or 1.5 σθ) robot 2 to 0.48 m.
# Tables: /work/coord/s6/points/.
# Then (session 6, helper points2): ambiguous sightings (unpaired, inside the pairing gate of
# two or more mapped points: 45–55% of the sightings without ids) update the state against
# their candidates' moment-matched observation (slam/ambiguous_sightings.py: the candidates'
# centroid, their spread added to R, scaled like a repeated sighting's noise since the same
# member is seen again and again; a full EKF update), never a pairing nor a new landmark.
# ATE (m) / wrong (by majority), the row above → this: 0.349 → 0.315, 0.400 → 0.200, 0.331 →
# 0.241, 0.349 → 0.319, 0.320 → 0.309 (Σ× the known runs 8.74 → 6.95); robot 2 is within
# 1.2× its known run (0.84×), robot 5 stays (1.12×). Without the spread's scaling the filter
# turns overconfident (robot 5: 18% of steps beyond 3σθ, 0.39 m); PDAF's likelihood weights
# instead of equal ones feed a robot whose heading is off the wrong neighbour as an almost
# hard pairing (robot 1 0.375 m); updating the robot alone (a Schmidt update, the map fixed)
# gives 0.353/0.207/0.245/0.330/0.288. Fragile: blending only sightings with ≥ 3 candidates
# takes robots 3 and 5 to 0.58 and 0.62 m (Tables: /work/coord/s6/points2/).
# Then (session 7, helper points3): the turn bound is tied to the heading σ alone, 1.5 σθ (a
# correction beyond 1.5 σ of the filter's own heading is not believed from < 3 landmarks),
# instead of 15° or 0.4 σθ. Identical results (re-localizing means σθ > 10°, so 1.5 σθ > 15°):
# the same on robots 1–5 for 1.1–3 σθ (robot 3 0.241 → 0.243 m at 3 σθ); only 1.0 σθ sends
# robot 1 to 0.51 m, while a fixed bound of 12° does (and robot 2 to 0.23 m). Not adopted:
# ``points.split_contested_constraint`` (the split point lay between its successors): it
# keeps robot 4's first anchor (σθ 8.4° → 1.6° at 47.8 s, as with ids), but robot 4 ends at
# 0.339 m, not better, and robots 1 and 5 lose (0.368, 0.380 m; Σ× 6.93 → 7.60). Tables:
# /work/coord/s7/points3/.
# Not adopted either (session 7, helper points4; Σ× 6.93 in the profile): scoring the
# re-localization window's hypotheses by D² + c × unpaired sightings instead of most pairings
# first (``points.relocalize_unpaired_cost``; c = 2 / 6 / 10 / 20 / ≥ 40: Σ× 24.1 / 7.9 /
# 10.0 / 7.2 / 7.2; robot 3 reaches 1.32× at c ≥ 20, robot 4 2.0×), repeats counted inside
# the window (``points.repeat_within_window``: 11.4, robot 4 1.09 m), a wider window gate
# (confidence 0.99 / 0.999: 9.5 / 15.3), a D² margin for equal-sized rivals (8.6–8.8), and
# the re-localization threshold (9 / 11 / 12 / 12.5 / 13°: 9.8 / 7.2 / 6.7 / 7.5 / 9.4 — a
# spike at 12°, not a plateau). Tables: /work/coord/s7/points4/.
_MRCLAM_WITHOUT_IDS: dict[str, Any] = {
    "points": {
        "method": "jcbb",
        "break_ties": True,
        "unique_pairings": True,
        "same_scan_exclusion": True,
        "min_observations": 3,
        "refine_tentatives": True,
        "lone_pairing_max_bearing_sigma_deg": 6.0,
        "lone_pairing_rival_confidence": 0.99,
        "split_contested": True,
        "relocalize_heading_sigma_deg": 10.0,
        "relocalize_window_scans": 6,
        "relocalize_margin": 2,
        "relocalize_min_landmarks": 3,
        "relocalize_max_turn_sigma_fraction": 1.5,
        "ambiguous_update": "joint",
        "ambiguous_weights": "uniform",
        "ambiguous_spread_repeats": True,
    },
}

RECOMMENDED: dict[str, dict[str, Any]] = {
    "sim": {},
    "carmen": _REAL_ODOMETRY,
    "rosbag": _REAL_ODOMETRY,
    "mrclam": _MRCLAM,
    "victoria": _VICTORIA,
}


#: Recommendations that apply only when the run associates by geometry (association.known off).
RECOMMENDED_WITHOUT_IDS: dict[str, dict[str, Any]] = {
    "mrclam": _MRCLAM_WITHOUT_IDS,
    "victoria": _VICTORIA_WITHOUT_IDS,
}


def recommended_without_ids(kind: str) -> dict[str, Any]:
    """The extra overrides for ``kind`` when observations are associated without their ids."""
    import copy

    return copy.deepcopy(RECOMMENDED_WITHOUT_IDS.get(kind, {}))


def recommended_config(kind: str, path: Path | None = None) -> dict[str, Any]:
    """The config overrides recommended for a source kind (a deep copy, safe to modify)."""
    import copy

    base = copy.deepcopy(RECOMMENDED.get(kind, {}))
    if kind != "auto":
        base.setdefault("source", {})["kind"] = kind
    return base
