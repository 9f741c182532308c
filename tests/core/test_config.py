"""The typed config schema: the three presets validate, and a bad file fails with the file and key named."""
from __future__ import annotations

from pathlib import Path

import pytest

from genie4d_core.config import (
    NODE_SCHEMAS,
    IngestSettings,
    VigsSlamSettings,
    field_docs,
    flatten,
    load_params_file,
    load_preset,
    to_flat,
)
from genie4d_core.errors import ConfigError


@pytest.mark.parametrize("preset", ["euroc", "tum", "phone"])
def test_presets_validate(preset: str) -> None:
    nodes = load_preset(preset)
    assert {"ingest", "vigs_slam"} <= set(nodes) <= set(NODE_SCHEMAS)
    assert isinstance(nodes["vigs_slam"], VigsSlamSettings) and isinstance(nodes["ingest"], IngestSettings)
    assert nodes["vigs_slam"].imu_rate_hz > 0


def test_phone_preset_values_reach_the_settings() -> None:
    s = load_preset("phone")["vigs_slam"]
    assert s.imu_rate_hz == 400.0 and s.gyro_noise_density == pytest.approx(2.0e-3)
    assert s.map == VigsSlamSettings().map  # untouched group keeps its defaults


def test_every_parameter_is_documented_typed_and_ranged() -> None:
    for schema in NODE_SCHEMAS.values():
        specs = flatten(schema)
        assert len({s.name for s in specs}) == len(specs)
        for s in specs:
            assert s.doc, f"{schema.__name__}.{s.name} has no docstring"
            assert s.check(s.default) is None, (s.name, s.default)
            if s.type in (int, float):
                assert s.min is not None and s.max is not None, f"{s.name}: numbers get a range"
    assert "map.enable" in {s.name for s in flatten(VigsSlamSettings)}
    assert "white-noise density" in field_docs(VigsSlamSettings)["gyro_noise_density"]
    rate = next(s for s in flatten(IngestSettings) if s.name == "rate")
    assert "x real time" in rate.description and "0.01..100.0" in rate.description


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(("text", "message"), [
    ("vigs_slam:\n  ros__parameters:\n    imu_rate_hzz: 200.0\n",
     "unknown parameter 'imu_rate_hzz' (did you mean imu_rate_hz"),
    ("vigs_slam:\n  ros__parameters:\n    imu_rate_hz: 200\n",
     "imu_rate_hz: expected a float, got 200 (int) (write 200.0"),
    ("vigs_slam:\n  ros__parameters:\n    imu_rate_hz: -5.0\n", "imu_rate_hz: -5.0 is below the minimum 1.0"),
    ("vigs_slam:\n  ros__parameters:\n    map:\n      enable: 1\n", "map.enable: expected true/false"),
    ("vigs_slam:\n  ros__parameters:\n    map.queue_depth: 0\n", "map.queue_depth: 0 is below the minimum 1"),
    ("ingest:\n  ros__parameters:\n    source: webcam\n",
     "source: 'webcam' is not available (available: bag, camera, capture"),
    ("ingest:\n  ros__parameters:\n    rate: 500.0\n", "rate: 500.0 is above the maximum 100.0"),
    ("vigs_slamm:\n  ros__parameters:\n    path_length: 5\n", "unknown node 'vigs_slamm' (did you mean vigs_slam"),
    ("vigs_slam:\n  path_length: 5\n", "exactly one key 'ros__parameters'"),
    ("vigs_slam: [\n", "not valid YAML"),
    ("/**:\n  ros__parameters:\n    rate: 2.0\n", "unknown parameter 'rate'"),
])
def test_bad_files_name_file_and_key(tmp_path: Path, text: str, message: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_params_file(path)
    assert str(path) in str(err.value) and message in str(err.value), str(err.value)


def test_wildcard_namespaced_and_builtin_sections(tmp_path: Path) -> None:
    path = _write(tmp_path, "/**:\n  ros__parameters:\n    use_sim_time: true\n"
                            "/robot/vigs_slam:\n  ros__parameters:\n    map: {enable: false, downscale: 4}\n")
    nodes = load_params_file(path)
    assert nodes["vigs_slam"].map.enable is False and nodes["vigs_slam"].map.downscale == 4
    flat = to_flat(nodes["vigs_slam"])
    assert flat["map.downscale"] == 4 and flat["odom_frame"] == "odom"


def test_missing_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_params_file(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match="unknown preset 'mars'"):
        load_preset("mars")


def test_semantic4d_settings_are_the_runner_config_plus_the_node() -> None:
    """One definition: every runner setting is a node parameter with the runner's default and docs."""
    import dataclasses

    from genie4d_core.config import Semantic4DSettings
    from genie4d_core.config.runners import RunnerConfig
    from genie4d_core.config.schema import field_docs, flatten

    assert issubclass(Semantic4DSettings, RunnerConfig)
    params = {p.name: p for p in flatten(Semantic4DSettings)}
    for f in dataclasses.fields(RunnerConfig):
        assert params[f.name].default == getattr(RunnerConfig(), f.name) and params[f.name].doc, f.name
    assert set(params) - {f.name for f in dataclasses.fields(RunnerConfig)} == {"nice", "queue_size", "odom_frame"}
    assert field_docs(Semantic4DSettings)["checkpoint"].startswith("Pairwise-model checkpoint")
