"""The config layering: defaults ← source recommendations ← file ← options."""

from __future__ import annotations

from pathlib import Path

from lineslam.configure import layered_config


def test_victoria_with_ids_keeps_the_files_odometry_covariance() -> None:
    config = layered_config("victoria")
    assert config.association.known
    assert config.source.victoria_odometry_sigma_scale == 1.0


def test_victoria_without_ids_gets_the_wider_odometry_and_point_settings() -> None:
    config = layered_config("victoria", overrides={"association": {"known": False}})
    assert not config.association.known
    assert config.source.victoria_odometry_sigma_scale == 5.0
    assert config.points.min_observations == 3
    assert config.points.method == "jcbb"


def test_an_option_still_wins_over_the_without_ids_recommendation(tmp_path: Path) -> None:
    overrides = {"association": {"known": False}, "source": {"victoria_odometry_sigma_scale": 2}}
    assert layered_config("victoria", overrides=overrides).source.victoria_odometry_sigma_scale == 2
    yaml_file = tmp_path / "c.yaml"
    yaml_file.write_text("association:\n  known: false\npoints:\n  min_observations: 1\n")
    from_file = layered_config("victoria", yaml_file)
    assert from_file.source.victoria_odometry_sigma_scale == 5.0  # the file turned ids off
    assert from_file.points.min_observations == 1  # and its own setting stays


def test_mrclam_without_ids_changes_the_point_settings_and_shares_the_noise_model() -> None:
    known = layered_config("mrclam", overrides={"association": {"known": True}})
    unknown = layered_config("mrclam", overrides={"association": {"known": False}})
    assert unknown.points.method == "jcbb"
    assert unknown.points != known.points
    # One noise model for both modes (sources/recommended.py): the calibrated commands, the
    # random-walk heading noise, the range-dependent σ and the sightings' time correlation.
    assert known.motion.theta_variance_per_rad_deg2 > 0.0 and known.source.mrclam_turn_scale < 1
    assert unknown.motion == known.motion
    assert unknown.source == known.source
    for name in ("range", "bearing"):
        for what in ("correlation", "time_s"):
            key = f"repeat_{name}_{what}"
            assert getattr(unknown.points, key) == getattr(known.points, key) != 0.0, key
    exclude = {"association", "points"}
    assert known.model_dump(exclude=exclude) == unknown.model_dump(exclude=exclude)


def test_other_sources_are_not_affected_by_association_mode() -> None:
    for kind in ("carmen", "sim"):
        known = layered_config(kind, overrides={"association": {"known": True}})
        unknown = layered_config(kind, overrides={"association": {"known": False}})
        exclude = {"association"}
        assert known.model_dump(exclude=exclude) == unknown.model_dump(exclude=exclude), kind
