"""Record the motion input's per-step increments on the development buildings, once, for offline
calibration of its covariance (benchmarks/motion_calibration.py reads what this writes).

    python benchmarks/motion_record.py --model icp --out DIR [--buildings orebro,csail]
        [--max-scans N] [--set key=value ...]

Runs each building at stage ``predict`` (the motion input alone, no SLAM) and writes
``DIR/{building}-{model}.npz`` with, per step k ≥ 1 (the increment from step k − 1 to k):

- ``stamps`` (N,), ``reference`` (N, 3): the reference pose at each step (NaN where none);
- ``u`` (N−1, 3), ``cov`` (N−1, 3, 3): the increment and covariance the filter was given;
- ``u_odom``, ``q_odom``: the wheel-odometry increment and its Q (the matcher's seed / prior);
- ``matched`` (N−1,) bool: the matcher's result was used (else the step fell back to odometry);
- ICP: ``rms_m``, ``correspondences``, ``overlap`` (of the winning match), ``seed_index`` (0: the
  odometry seed won; 1…: an extra seed of motion.icp_recovery); scan-to-map: ``hessian``
  (the raw (x, y, θ) block of small_gicp's H, NaN on fallback), ``u_match`` (the match before
  odometry fusion).

For ICP, record with ``motion.icp.covariance_scale=1`` and zero floors (the default here) so
``cov`` is the raw (Λ_icp + prior)⁻¹: the increment itself does not depend on those settings.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

sys.path.insert(0, str(Path(__file__).parent))

RAW_ICP = {
    "motion": {"icp": {"covariance_scale": 1.0, "min_sigma_xy_m": 0.0, "min_sigma_theta_deg": 0.0}}
}


def record(
    building: Any, model: str, data: Path, extra: dict[str, Any], max_scans: int | None, out: Path
) -> Path:
    import numpy as np

    import lineslam.frontend.icp as icp_module
    import lineslam.frontend.scan_to_map as s2m_module
    import lineslam.slam.motion as motion_module
    from lineslam.config import load_config, merge_overrides
    from lineslam.evaluate import interpolate_poses, truth_at_steps
    from lineslam.jobs.runner import run_source
    from lineslam.sources import guess_kind
    from lineslam.sources.recommended import recommended_config
    from lineslam.sources.tum import read_tum

    rows: list[dict[str, Any]] = []
    current: dict[str, Any] = {}

    original_icp = icp_module.icp

    def icp_spy(reference: Any, points: Any, seed: Any, params: Any, prior: Any = None) -> Any:
        result = original_icp(reference, points, seed, params, prior)
        current.update(
            rms_m=result.rms_m, correspondences=result.correspondences, overlap=result.overlap
        )
        return result

    import lineslam.frontend.icp_failure as failure_module

    original_reseeds = failure_module.match_with_reseeds

    def reseeds_spy(*args: Any, **kwargs: Any) -> Any:
        result, index = original_reseeds(*args, **kwargs)
        # The winner's figures (the spy above saw the last of several runs).
        current.update(
            rms_m=result.rms_m,
            correspondences=result.correspondences,
            overlap=result.overlap,
            seed_index=index,
        )
        return result, index

    failure_module.match_with_reseeds = reseeds_spy  # type: ignore[assignment]
    original_information = s2m_module.ScanToMapMatcher._information

    def information_spy(self: Any, h: Any, u: Any) -> Any:
        current.update(hessian=np.array(h, dtype=float), u_match=np.array(u, dtype=float))
        return original_information(self, h, u)

    def wrap(cls: Any) -> Any:
        original = cls.increment

        def increment(self: Any, scan: Any, u_odom: Any, q_odom: Any, has_odometry: bool) -> Any:
            current.clear()
            u, q, source = original(self, scan, u_odom, q_odom, has_odometry)
            rows.append(
                {
                    **current,
                    "u": np.array(u, float),
                    "cov": np.array(q, float),
                    "u_odom": np.array(u_odom, float),
                    "q_odom": np.array(q_odom, float),
                    "matched": source != "odometry",
                }
            )
            return u, q, source

        cls.increment = increment
        return original

    icp_module.icp = icp_spy
    s2m_module.ScanToMapMatcher._information = information_spy
    target = motion_module.IcpMotion if model == "icp" else motion_module.ScanToMapMotion
    wrap(target)

    path = data / building.log
    kind = guess_kind(path)
    overrides = merge_overrides(
        building.overrides, {"stage": "predict", "motion": {"model": model}}
    )
    if model == "icp":
        overrides = merge_overrides(overrides, RAW_ICP)
    overrides = merge_overrides(overrides, extra)
    if max_scans is not None:
        overrides = merge_overrides(overrides, {"source": {"max_scans": max_scans}})
    config = load_config(None, overrides, base=recommended_config(kind, path))
    result = run_source(path, kind, config)
    if building.reference is not None:
        stamps, ref_poses = read_tum(data / building.reference)
        ref = interpolate_poses(stamps, ref_poses, result.stamps, max_gap_s=1.0)
    else:
        ref = truth_at_steps(result)
    n = len(rows)
    if n != result.steps - 1:
        raise SystemExit(f"{building.name}: {n} increments for {result.steps} steps")
    nan3 = np.full(3, np.nan)
    arrays: dict[str, Any] = {
        "stamps": result.stamps,
        "reference": ref,
        "poses": result.poses,
        "u": np.array([r["u"] for r in rows]).reshape(n, 3),
        "cov": np.array([r["cov"] for r in rows]).reshape(n, 3, 3),
        "u_odom": np.array([r["u_odom"] for r in rows]).reshape(n, 3),
        "q_odom": np.array([r["q_odom"] for r in rows]).reshape(n, 3, 3),
        "matched": np.array([r["matched"] for r in rows], dtype=bool),
    }
    if model == "icp":
        for key in ("rms_m", "correspondences", "overlap", "seed_index"):
            arrays[key] = np.array([float(r.get(key, np.nan)) for r in rows])
    else:
        arrays["hessian"] = np.array(
            [r.get("hessian", np.full((3, 3), np.nan)) for r in rows]
        ).reshape(n, 3, 3)
        arrays["u_match"] = np.array([r.get("u_match", nan3) for r in rows]).reshape(n, 3)
    out.mkdir(parents=True, exist_ok=True)
    file = out / f"{building.name}-{model}.npz"
    tmp = file.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(file)
    return file


def main() -> None:
    from buildings import BUILDINGS, _parse_set

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_data = os.environ.get("LINESLAM_DATA", str(Path(__file__).parents[2] / "shared/data"))
    parser.add_argument("--data", type=Path, default=Path(default_data))
    parser.add_argument("--buildings", default=",".join(b.name for b in BUILDINGS))
    parser.add_argument("--model", choices=("icp", "scan_to_map"), default="icp")
    parser.add_argument("--max-scans", type=int, default=None)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--set", action="append", default=[], help="config key=value")
    args = parser.parse_args()
    try:
        os.nice(5)
    except OSError:
        pass
    extra = _parse_set(args.set)
    for b in BUILDINGS:
        if b.name in args.buildings.split(","):
            print(record(b, args.model, args.data, extra, args.max_scans, args.out), flush=True)


if __name__ == "__main__":
    main()
