"""Config validation: bad values are rejected with one clear line naming the key."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from lineslam.config import Config, MotionConfig, dump_config, load_config
from lineslam.errors import ConfigError


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        ({"motion": {"sigma_xy_m": -0.1}}, "motion.sigma_xy_m"),
        ({"association": {"confidence": 1.5}}, "association.confidence"),
        ({"association": {"confidence": 0.0}}, "association.confidence"),
        ({"stage": "mapping"}, "stage"),
        ({"map": {"min_observations": 0}}, "map.min_observations"),
        ({"motion": {"speed": 1}}, "motion.speed"),
        # Finite but absurd: it would overflow where the filter squares it (a fuzzed config).
        ({"ekf": {"first_estimate_lever_m": 1e300}}, "first_estimate_lever_m"),
        ({"ekf": {"first_estimate_sigma_deg": 1e5}}, "ekf.first_estimate_sigma_deg"),
        ({"extraction": {"range_sigma_m": 1e200}}, "range_sigma_m"),
    ],
)
def test_bad_values_are_rejected_with_one_line(overrides: dict, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(None, overrides)
    message = str(info.value)
    assert "\n" not in message
    assert key in message


def test_yaml_file_round_trip(tmp_path: Path) -> None:
    config = load_config(None, {"stage": "augment", "map": {"min_observations": 3}})
    path = tmp_path / "config.yaml"
    path.write_text(dump_config(config))
    again = load_config(path)
    assert again == config


def test_file_errors_name_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("stage: [unclosed\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml"):
        load_config(bad)
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text("association:\n  confidence: 2\n")
    with pytest.raises(ConfigError, match=r"wrong\.yaml: association\.confidence"):
        load_config(wrong)
    with pytest.raises(ConfigError, match=r"missing\.yaml"):
        load_config(tmp_path / "missing.yaml")
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(bytes(range(256)))
    with pytest.raises(ConfigError, match=r"binary\.yaml: not a text"):
        load_config(binary)


def test_options_override_file(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"stage": "predict", "sim": {"seed": 5}}))
    config = load_config(path, {"stage": "slam"})
    assert config.stage == "slam" and config.sim.seed == 5


def test_motion_noise_defaults_and_scaling() -> None:
    q = Config().motion.covariance(np.array([0.1, 0.0, 0.0]))
    np.testing.assert_allclose(np.sqrt(np.diag(q)), [0.025, 0.025, np.deg2rad(2.0)])
    scaled = MotionConfig(sigma_xy_m=0.0, sigma_theta_deg=0.0, xy_per_m=0.1, theta_per_rad_deg=10)
    q = scaled.covariance(np.array([2.0, 0.0, 0.5]))
    np.testing.assert_allclose(np.sqrt(q[0, 0]), 0.2)
    np.testing.assert_allclose(np.sqrt(q[2, 2]), np.deg2rad(5.0))


def test_new_feature_gate_must_contain_the_association_gate() -> None:
    with pytest.raises(ConfigError, match="new_feature_confidence"):
        load_config(None, {"association": {"confidence": 0.99, "new_feature_confidence": 0.9}})
