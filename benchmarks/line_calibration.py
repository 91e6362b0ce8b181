"""Calibrate the line observation noise against the reference poses (lineslam.line_calibration).

    python benchmarks/line_calibration.py --out DIR [--buildings orebro,csail] [--max-scans N]
        [--reference-error reference-error.json] [--set key=value ...]

For each development building: the scans' lines (the default laser extraction config, or
``--set extraction.*``), each scan placed at its reference pose; keyframes every 0.5 m or 15°;
unambiguous line pairs between consecutive keyframes; their innovation against the predicted
covariance (fit covariance + wall model error + the reference's own per-pose error from
reference-error.json). Writes ``DIR/{building}-pairs.npz`` (cache: reused unless --refresh)
and ``DIR/line-calibration.md/json``: NIS before (today's default) / after (fitted
leave-one-building-out) per building, NIS against segment length / range / point count, fits.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import pickle
import sys
from pathlib import Path
from typing import Any

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

sys.path.insert(0, str(Path(__file__).parent))

import numpy as np  # noqa: E402

from lineslam.line_calibration import (  # noqa: E402
    TERMS,
    Gate,
    LineFit,
    NoiseModel,
    Pairs,
    ScanLines,
    fit_line_noise,
    map_innovations,
    match_pairs,
    mixture_nll,
    nis_summary,
    segment_point_counts,
)

KEYFRAME_M = 0.5
KEYFRAME_RAD = math.radians(15.0)
BINS = {
    "length_m": [0.3, 0.6, 1.0, 2.0, 4.0, math.inf],
    "range_m": [0.0, 1.5, 3.0, 6.0, 12.0, math.inf],
    "points": [0, 15, 30, 60, 120, math.inf],
}


def building_frames(
    building: Any,
    data: Path,
    extra: dict[str, Any],
    max_scans: int | None,
    keyframe: tuple[float, float] = (KEYFRAME_M, KEYFRAME_RAD),
) -> tuple[list[ScanLines], float]:
    """The building's keyframes (lines at reference poses) and the range_sigma_m used."""
    from lineslam.config import load_config, merge_overrides
    from lineslam.evaluate import interpolate_poses
    from lineslam.frontend.line_extraction import extract_lines, scan_points
    from lineslam.records import ScanRecord
    from lineslam.sources import guess_kind, open_source, read_tum
    from lineslam.sources.recommended import recommended_config

    path = data / building.log
    kind = guess_kind(path)
    overrides = merge_overrides(building.overrides, extra)
    if max_scans is not None:
        overrides = merge_overrides(overrides, {"source": {"max_scans": max_scans}})
    config = load_config(None, overrides, base=recommended_config(kind, path))
    params = config.extraction
    stamps, ref_poses = read_tum(data / building.reference)
    frames: list[ScanLines] = []
    last: np.ndarray | None = None
    with open_source(path, config.source) as source:
        for record in source:
            if not isinstance(record, ScanRecord):
                continue
            pose = interpolate_poses(stamps, ref_poses, np.array([record.stamp]), 1.0)[0]
            if not np.all(np.isfinite(pose)):
                continue
            if last is not None:
                moved = float(np.hypot(*(pose[:2] - last[:2])))
                turned = abs(math.remainder(float(pose[2] - last[2]), 2 * math.pi))
                if moved < keyframe[0] and turned < keyframe[1]:
                    continue
            last = pose
            obs = extract_lines(record, params)
            pts, _ = scan_points(record, params)
            counts = segment_point_counts(pts, obs.lines, obs.endpoints, params.split_distance_m)
            frames.append(ScanLines(pose, obs.lines, obs.covariances, obs.endpoints, counts))
    return frames, params.range_sigma_m


def frame_pairs(frames: list[ScanLines], gaps: list[int]) -> dict[int, Pairs]:
    """Matched pairs of keyframe k with k + gap, per gap."""
    return {
        g: Pairs.concat([match_pairs(frames[k], frames[k + g]) for k in range(len(frames) - g)])
        for g in gaps
    }


def cached_frames(
    building: Any, args: argparse.Namespace, extra: dict[str, Any]
) -> tuple[list[ScanLines], float]:
    file = args.out / f"{building.name}-frames.pkl"
    if file.exists() and not args.refresh:
        with file.open("rb") as f:
            return pickle.load(f)
    keyframe = (args.keyframe_m, math.radians(args.keyframe_deg))
    found = building_frames(building, args.data, extra, args.max_scans, keyframe)
    tmp = file.with_suffix(".tmp")
    with tmp.open("wb") as f:
        pickle.dump(found, f)
    tmp.replace(file)
    return found


def save_pairs(file: Path, pairs: Pairs, range_sigma: float) -> None:
    tmp = file.with_suffix(".tmp.npz")
    np.savez_compressed(
        tmp,
        v=pairs.v,
        terms=pairs.terms,
        length_m=pairs.length_m,
        range_m=pairs.range_m,
        points=pairs.points,
        range_sigma_m=range_sigma,
    )
    tmp.replace(file)


def load_pairs(file: Path) -> tuple[Pairs, float]:
    z = np.load(file)
    pairs = Pairs(z["v"], z["terms"], z["length_m"], z["range_m"], z["points"])
    return pairs, float(z["range_sigma_m"])


def _reference_jitter(path: Path | None) -> dict[str, tuple[float, float]]:
    """Per building (r_xy m, r_θ rad): the reference's robust per-pose error."""
    if path is None or not path.exists():
        return {}
    out = {}
    for row in json.loads(path.read_text()):
        rxy = 0.5 * (row["robust_sd_x_m"] + row["robust_sd_y_m"])
        out[row["building"]] = (rxy, math.radians(row["robust_sd_theta_deg"]))
    return out


def _with_ref(model: NoiseModel, ref: tuple[float, float]) -> NoiseModel:
    return NoiseModel(model.fit_scale, model.sigma_rho_m, model.sigma_phi_rad, *ref)


def _fmt(x: float, digits: int = 3) -> str:
    return "—" if not math.isfinite(x) else f"{x:.{digits}g}"


def _cell(values: np.ndarray) -> str:
    s = nis_summary(values)
    if s["n"] == 0:
        return "—"
    return f"{_fmt(s['median_ratio'], 2)} / {s['in95']:.2f} ({s['n']})"


def binned(pairs: Pairs, nis: np.ndarray, key: str) -> list[str]:
    edges = BINS[key]
    values = getattr(pairs, key)
    cells = []
    for lo, hi in itertools.pairwise(edges):
        cells.append(_cell(nis[(values >= lo) & (values < hi)]))
    return cells


def _model_text(m: NoiseModel, range_sigma: float) -> str:
    return (
        f"fit×{m.fit_scale:.2f} (range_sigma_m {m.range_sigma_m(range_sigma):.3f}) + "
        f"σρ {100 * m.sigma_rho_m:.2f} cm, σφ {math.degrees(m.sigma_phi_rad):.2f}°"
    )


def report(
    pairs: dict[str, Pairs],
    refs: dict[str, tuple[float, float]],
    default: NoiseModel,
    range_sigma: float,
    fit_scale: bool,
) -> tuple[str, dict[str, Any]]:
    names = list(pairs)
    gate = Gate()
    baked = {n: pairs[n].with_reference(*refs.get(n, (0.0, 0.0))) for n in names}
    start = NoiseModel().baked()
    rows, fits = [], {}
    after_nis: dict[str, np.ndarray] = {}
    for name in names:
        train = Pairs.concat([baked[o] for o in names if o != name])
        fit = fit_line_noise(train, start, gate, fit_scale)
        fits[name] = fit
        held, before = fit.model.baked(), default.baked()
        nis_b, nis_a = baked[name].nis(before), baked[name].nis(held)
        after_nis[name] = nis_a
        nll_b = mixture_nll(baked[name], before, fit.outlier_share, gate.uniform_density)
        nll_a = mixture_nll(baked[name], held, fit.outlier_share, gate.uniform_density)
        rows.append((name, nis_b, nis_a, fit, nll_b, nll_a))
    everything = Pairs.concat([baked[n] for n in names])
    all_fit = fit_line_noise(everything, start, gate, fit_scale)

    lines = [
        "Pairs: unambiguous line pairs between keyframes (by default every 0.5 m / 15°; "
        f"see the command line) at their reference poses; gate {gate.rho_m} m / "
        f"{math.degrees(gate.phi_rad):.0f}°, overlap ≥ {gate.overlap_m} m, no second candidate "
        f"inside {gate.ambiguity}× the gate. Reference jitter per pose (r_xy, r_θ) from "
        "reference-error.json. Cells: median NIS / χ²(2) median (ideal 1) / share inside the "
        "95% χ²(2) bound (ideal 0.95) (pairs).",
        "",
        f"BEFORE = today's default: {_model_text(default, range_sigma)}. AFTER = fitted on the "
        f"other buildings ({'scale + constant' if fit_scale else 'constant only'}).",
        f"Fit on all buildings: {_model_text(all_fit.model, range_sigma)}, outliers "
        f"{100 * all_fit.outlier_share:.1f}%.",
        "",
        "| building | pairs | ref r_xy cm / r_θ ° | BEFORE | AFTER (held out) | held-out NLL "
        "before → after | fit on the others | outliers |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, nis_b, nis_a, fit, nll_b, nll_a in rows:
        ref = refs.get(name, (0.0, 0.0))
        lines.append(
            f"| {name} | {len(pairs[name])} | {100 * ref[0]:.1f} / {math.degrees(ref[1]):.2f} | "
            f"{_cell(nis_b)} | {_cell(nis_a)} | {nll_b:.3f} → {nll_a:.3f} | "
            f"{_model_text(fit.model, range_sigma)} | {100 * fit.outlier_share:.1f}% |"
        )
    for key, label in (
        ("length_m", "segment length m"),
        ("range_m", "range m"),
        ("points", "points"),
    ):
        edges = BINS[key]
        heads = [f"{lo:g}–{hi:g}" for lo, hi in itertools.pairwise(edges)]
        lines += [
            "",
            f"**NIS against the pair's {label}** (all buildings pooled; BEFORE, then "
            "AFTER held out)",
            "",
            "| way | " + " | ".join(heads) + " |",
            "|---|" + "---|" * len(heads),
        ]
        nis_b = np.concatenate([r[1] for r in rows])
        nis_a = np.concatenate([after_nis[n] for n in names])
        lines.append("| BEFORE | " + " | ".join(binned(everything, nis_b, key)) + " |")
        lines.append("| AFTER | " + " | ".join(binned(everything, nis_a, key)) + " |")
    js = {
        "terms": list(TERMS),
        "range_sigma_m": range_sigma,
        "all": _fit_json(all_fit, range_sigma),
        "held_out": {n: _fit_json(f, range_sigma) for n, f in fits.items()},
        "nis": {
            r[0]: {
                "before": nis_summary(r[1]),
                "after": nis_summary(r[2]),
                "nll_before": r[4],
                "nll_after": r[5],
            }
            for r in rows
        },
    }
    return "\n".join(lines) + "\n", js


def gap_profile(
    by_gap: dict[int, dict[str, Pairs]],
    refs: dict[str, tuple[float, float]],
    default: NoiseModel,
    range_sigma: float,
) -> tuple[str, dict[str, Any]]:
    """BEFORE NIS per building and gap, and the model fitted on all buildings per gap: whether
    the error decorrelates as the two views move apart."""
    names = list(next(iter(by_gap.values())))
    lines = [
        "",
        "**By keyframe gap** (pairs k, k + gap; BEFORE per building, then the model "
        "fitted on all buildings at that gap alone)",
        "",
        "| gap | " + " | ".join(names) + " | fit on all (this gap) |",
        "|---|" + "---|" * (len(names) + 1),
    ]
    js: dict[str, Any] = {}
    for g, per in by_gap.items():
        baked = {n: per[n].with_reference(*refs.get(n, (0.0, 0.0))) for n in names}
        cells = [_cell(baked[n].nis(default.baked())) for n in names]
        pooled = Pairs.concat(list(baked.values()))
        fit_text = "—"
        if len(pooled) >= 10:
            fit = fit_line_noise(pooled, NoiseModel().baked(), Gate(), True)
            fit_text = (
                f"{_model_text(fit.model, range_sigma)}, outliers {100 * fit.outlier_share:.1f}%"
            )
            js[str(g)] = _fit_json(fit, range_sigma)
        lines.append(f"| {g} | " + " | ".join(cells) + f" | {fit_text} |")
    return "\n".join(lines) + "\n", js


MAP_BINS = [1, 2, 4, 8, 16, 32, 64, 128, math.inf]


def map_report(
    frames: dict[str, list[ScanLines]],
    refs: dict[str, tuple[float, float]],
    models_text: str,
    range_sigma: float,
) -> tuple[str, dict[str, Any]]:
    """NIS of sightings against the map fused from earlier sightings, per model: per building
    and against the number of earlier sightings N."""
    models = []
    for item in models_text.split(";"):
        scale, rho_cm, phi_deg = (float(x) for x in item.split(":"))
        models.append(NoiseModel(scale, rho_cm / 100.0, math.radians(phi_deg)))
    names = list(frames)
    heads = [f"{lo:g}–{hi:g}" for lo, hi in itertools.pairwise(MAP_BINS)]
    per_building = [
        "",
        "**Against the map** (each sighting vs the line fused from the earlier "
        "sightings of that wall at the reference poses; cells as above)",
        "",
        "| model | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    by_n = [
        "",
        "**Against the map, by earlier sightings N** (all buildings pooled)",
        "",
        "| model | " + " | ".join(heads) + " |",
        "|---|" + "---|" * len(heads),
    ]
    js: dict[str, Any] = {}
    for model in models:
        label = _model_text(model, range_sigma)
        cells, all_nis, all_n = [], [], []
        for name in names:
            ref = refs.get(name, (0.0, 0.0))
            nis, n = map_innovations(frames[name], _with_ref(model, ref))
            cells.append(_cell(nis))
            all_nis.append(nis)
            all_n.append(n)
            js.setdefault(label, {})[name] = nis_summary(nis)
        nis, n = np.concatenate(all_nis), np.concatenate(all_n)
        bins = [_cell(nis[(n >= lo) & (n < hi)]) for lo, hi in itertools.pairwise(MAP_BINS)]
        per_building.append(f"| {label} | " + " | ".join(cells) + " |")
        by_n.append(f"| {label} | " + " | ".join(bins) + " |")
    return "\n".join(per_building + by_n) + "\n", js


def _fit_json(fit: LineFit, range_sigma: float) -> dict[str, float]:
    m = fit.model
    return {
        "fit_scale": m.fit_scale,
        "range_sigma_m": m.range_sigma_m(range_sigma),
        "line_sigma_rho_m": m.sigma_rho_m,
        "line_sigma_phi_deg": math.degrees(m.sigma_phi_rad),
        "outlier_share": fit.outlier_share,
        "nll_per_pair": fit.nll_per_pair,
        "pairs": fit.pairs,
    }


def main() -> None:
    from buildings import BUILDINGS, _parse_set
    from lineslam.config import load_config
    from lineslam.sources.recommended import recommended_config

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_data = os.environ.get("LINESLAM_DATA", str(Path(__file__).parents[2] / "shared/data"))
    parser.add_argument("--data", type=Path, default=Path(default_data))
    names = [b.name for b in BUILDINGS if b.reference is not None]
    parser.add_argument("--buildings", default=",".join(names))
    parser.add_argument("--max-scans", type=int, default=None)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--reference-error", type=Path, default=None)
    parser.add_argument("--no-reference-jitter", action="store_true")
    parser.add_argument("--constant-only", action="store_true", help="fit σρ, σφ only")
    parser.add_argument("--refresh", action="store_true")
    parser.add_argument("--name", default="line-calibration")
    parser.add_argument(
        "--map-models",
        default="",
        help="SCALE:RHO_CM:PHI_DEG;... models for the map test (sightings vs the fused map)",
    )
    parser.add_argument("--keyframe-m", type=float, default=KEYFRAME_M)
    parser.add_argument("--keyframe-deg", type=float, default=math.degrees(KEYFRAME_RAD))
    parser.add_argument("--gaps", default="1,4,16", help="keyframe gaps of the pairs")
    parser.add_argument("--fit-gap", type=int, default=None, help="gap fitted (default: all)")
    parser.add_argument("--set", action="append", default=[], help="config key=value")
    args = parser.parse_args()
    try:
        os.nice(5)
    except OSError:
        pass
    extra = _parse_set(args.set)
    args.out.mkdir(parents=True, exist_ok=True)
    gaps = [int(g) for g in args.gaps.split(",")]
    by_gap: dict[int, dict[str, Pairs]] = {g: {} for g in gaps}
    frames: dict[str, list[ScanLines]] = {}
    range_sigma = math.nan
    for b in BUILDINGS:
        if b.name not in args.buildings.split(",") or b.reference is None:
            continue
        frames[b.name], range_sigma = cached_frames(b, args, extra)
        files = {g: args.out / f"{b.name}-gap{g}-pairs.npz" for g in gaps}
        if all(f.exists() for f in files.values()) and not args.refresh:
            for g, f in files.items():
                by_gap[g][b.name], range_sigma = load_pairs(f)
        else:
            found = frame_pairs(frames[b.name], gaps)
            for g, f in files.items():
                save_pairs(f, found[g], range_sigma)
                by_gap[g][b.name] = found[g]
        print(b.name, {g: len(by_gap[g][b.name]) for g in gaps}, flush=True)
    names = list(by_gap[gaps[0]])
    if args.fit_gap is None:
        pairs = {n: Pairs.concat([by_gap[g][n] for g in gaps]) for n in names}
    else:
        pairs = by_gap[args.fit_gap]
    refs = {} if args.no_reference_jitter else _reference_jitter(args.reference_error)
    cfg = load_config(None, extra, base=recommended_config("carmen")).association
    default = NoiseModel(1.0, cfg.line_sigma_rho_m, math.radians(cfg.line_sigma_phi_deg))
    text, js = report(pairs, refs, default, range_sigma, not args.constant_only)
    text = f"Gaps (keyframes apart) pooled in the fit: {args.fit_gap or gaps}.\n\n" + text
    profile, js["by_gap"] = gap_profile(by_gap, refs, default, range_sigma)
    text += profile
    if args.map_models:
        map_text, js["map"] = map_report(frames, refs, args.map_models, range_sigma)
        text += map_text
    (args.out / f"{args.name}.md").write_text(text)
    (args.out / f"{args.name}.json").write_text(json.dumps(js, indent=1))
    print(text)


if __name__ == "__main__":
    main()
