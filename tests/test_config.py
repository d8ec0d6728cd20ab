from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest

from uwb_companion.config import Config, config_to_dict, load_config, parse_config
from uwb_companion.errors import ConfigError


def test_default_toml_equals_embedded_defaults(repo_root: Path) -> None:
    cfg = load_config(repo_root / "config" / "default.toml")
    assert dataclasses.replace(cfg, source="<defaults>") == Config()


def test_default_toml_documents_every_key(repo_root: Path) -> None:
    table = tomllib.loads((repo_root / "config" / "default.toml").read_text())

    def keys(d: dict[str, object], prefix: str = "") -> set[str]:
        out: set[str] = set()
        for k, v in d.items():
            out |= keys(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k}
        return out

    assert keys(table) == keys(config_to_dict(Config()))


def test_unknown_key_is_an_error_naming_file_and_key(tmp_path: Path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("[can]\nbitrat = 5\n")
    with pytest.raises(ConfigError, match=r"c\.toml: unknown key \[can\]\.bitrat"):
        load_config(p)


def test_bad_value_names_file_key_value_and_expectation(tmp_path: Path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("[can]\nbitrate = -5\n")
    with pytest.raises(ConfigError, match=r"c\.toml: \[can\]\.bitrate must be > 0, got -5"):
        load_config(p)


@pytest.mark.parametrize(
    ("table", "pattern"),
    [
        ({"can": {"interface": "pcan"}}, r"\[can\]\.interface must be one of"),
        ({"can": {"fd": "yes"}}, r"\[can\]\.fd must be a boolean, got 'yes'"),
        ({"receivers": {"count": 7}}, r"thomson layout has 4, 5, 6 or 8"),
        ({"receivers": {"offsets_ticks": [1, 2]}}, r"offsets_ticks must have 5 entries .*got 2"),
        ({"daemon": {"stats_interval_s": float("inf")}}, r"must be a finite number, got inf"),
        ({"solver": {"max_range_m": float("nan")}}, r"must be a finite number, got nan"),
        ({"receivers": {"positions_m": [[0, 0]]}}, r"positions_m\[0\] must be an array of 3"),
        ({"mavlink": {"system_id": 255}}, r"\[mavlink\]\.system_id must be <= 254"),
        ({"nope": {}}, r"unknown table \[nope\]"),
    ],
)
def test_validation_messages(table: dict[str, object], pattern: str) -> None:
    with pytest.raises(ConfigError, match=pattern):
        parse_config(table, "x.toml")


def test_nested_tables_and_int_as_float() -> None:
    cfg = parse_config({"mavlink": {"obstacle_distance": {"enabled": True, "rate_hz": 5}}})
    assert cfg.mavlink.obstacle_distance.enabled is True
    assert cfg.mavlink.obstacle_distance.rate_hz == 5.0
    assert isinstance(cfg.mavlink.obstacle_distance.rate_hz, float)


_TETRA = [[0.1, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, 0.3], [-0.1, -0.1, -0.1]]


def test_positions_give_the_count() -> None:
    assert parse_config({"receivers": {"positions_m": _TETRA}}).receivers.count == 4


def test_positions_become_tuples() -> None:
    cfg = parse_config({"receivers": {"count": 4, "positions_m": _TETRA}})
    assert cfg.receivers.positions_m[3] == pytest.approx((-0.1, -0.1, -0.1))


def test_a_flat_array_is_accepted_only_when_asked() -> None:
    flat = [[0.1, 0, 0], [0, 0.1, 0], [-0.1, 0, 0], [0, -0.1, 0]]
    cfg = parse_config({"receivers": {"positions_m": flat, "allow_coplanar": True}})
    assert cfg.receivers.count == 4
    with pytest.raises(ConfigError, match="allow_coplanar"):
        parse_config({"receivers": {"positions_m": flat}}, "x.toml")


@pytest.mark.parametrize(
    ("positions", "pattern"),
    [
        ([[0.1 * i, 0.0, 0.0] for i in range(4)], r"receivers are collinear"),
        ([[0.1, 0, 0], [0, 0.1, 0], [-0.1, 0, 0], [0, -0.1, 0]], r"receivers are coplanar"),
        (
            [[0.1, 0, 0], [0.1, 0, 0.0001], [0, 0.2, 0], [0, 0, 0.3]],
            r"receivers 0 and 1 .*coincident",
        ),
        ([[0.0, 0.0, 0.0]] * 5, r"coincident"),
    ],
)
def test_degenerate_receiver_layouts_fail_at_config_time(
    positions: list[list[float]], pattern: str
) -> None:
    with pytest.raises(ConfigError, match=pattern):
        parse_config({"receivers": {"positions_m": positions}}, "x.toml")


@pytest.mark.parametrize(
    ("table", "pattern"),
    [
        ({"receivers": {"radius_m": 1e308}}, r"\[receivers\]\.radius_m must be <= 10"),
        ({"receivers": {"radius_m": 1e-300}}, r"\[receivers\]\.radius_m must be >= 0.01"),
        ({"logging": {"file_max_mb": 1e308}}, r"\[logging\]\.file_max_mb must be <= "),
        ({"mavlink": {"attitude_rate_hz": 1e-300}}, r"attitude_rate_hz must be >= 0.1"),
        ({"mavlink": {"timesync_interval_s": 1e-6}}, r"timesync_interval_s must be >= 0.1"),
        ({"mavlink": {"position_rate_hz": 1e-300}}, r"position_rate_hz must be 0 .* or >= 0.1"),
        ({"tracker": {"accel_noise_m_s2": 1e-300}}, r"accel_noise_m_s2 must be >= 1e-09"),
        ({"tracker": {"history_s": 1e300}}, r"history_s must be within \+-1e\+09"),
        ({"sim": {"noise_ticks": 1e300}}, r"noise_ticks must be within"),
        ({"recording": {"flush_interval_s": 1e-9}}, r"flush_interval_s must be >= 0.01"),
    ],
)
def test_absurd_numbers_are_rejected(table: dict[str, object], pattern: str) -> None:
    with pytest.raises(ConfigError, match=pattern):
        parse_config(table, "x.toml")


def test_binary_config_is_a_config_error_naming_the_file(tmp_path: Path) -> None:
    p = tmp_path / "bin.toml"
    p.write_bytes(b'[can]\nchannel = "\xff\xfe"\n')
    with pytest.raises(ConfigError, match=r"bin\.toml: not a UTF-8 text file \(byte 0xff"):
        load_config(p)


def test_endless_config_file_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match=r"/dev/zero: larger than 1 MiB"):
        load_config("/dev/zero")


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "absent.toml")


def test_tracker_neighbour_altitudes_table(tmp_path: Path) -> None:
    p = tmp_path / "c.toml"
    p.write_text('[tracker]\nneighbour_altitude_m = { "12" = 3, "13" = 5.5 }\n')
    cfg = load_config(p)
    assert cfg.tracker.neighbour_altitude_m == {"12": 3.0, "13": 5.5}
    assert isinstance(cfg.tracker.neighbour_altitude_m["12"], float)
    assert config_to_dict(cfg)["tracker"]["neighbour_altitude_m"] == {"12": 3.0, "13": 5.5}


@pytest.mark.parametrize(
    ("table", "pattern"),
    [
        ({"neighbour_altitude_m": {"x": 1.0}}, r"keys must be emitter ids"),
        ({"neighbour_altitude_m": {"70000": 1.0}}, r"keys must be emitter ids"),
        ({"neighbour_altitude_m": {"1": "high"}}, r"neighbour_altitude_m\.1 must be a number"),
        ({"neighbour_altitude_m": [1.0]}, r"neighbour_altitude_m must be a table of a number"),
        ({"range_prior_min_m": 60.0}, r"range_prior_max_m .* must be > range_prior_min_m"),
    ],
)
def test_tracker_validation(table: dict[str, object], pattern: str) -> None:
    with pytest.raises(ConfigError, match=pattern):
        parse_config({"tracker": table}, "x.toml")


def test_a_recorded_config_with_removed_keys_still_loads() -> None:
    """A recording made before [mavlink.*].k_sigma was removed replays: the key is dropped
    (and named), while a user's own config still gets the message."""
    from uwb_companion.config import parse_config, removed_keys_in

    table = {"mavlink": {"obstacle_distance_3d": {"k_sigma": 2.0, "rate_hz": 15.0}}}
    assert removed_keys_in(table) == ["mavlink.obstacle_distance_3d.k_sigma"]
    cfg = parse_config(table, "rec.mcap (recorded config)", recorded=True)
    assert cfg.mavlink.obstacle_distance_3d.rate_hz == 15.0
    with pytest.raises(ConfigError, match="k_sigma was removed"):
        parse_config(table, "my.toml")
