from pathlib import Path

import pytest

from edge_omen.config import Config, load_config
from edge_omen.errors import ConfigError


def test_defaults_serve_the_simulated_world():
    cfg = load_config(env={})
    assert cfg == Config()
    assert cfg.sequence.keyframe_hz == 2.0 and cfg.sequence.duration_s == 20.0


def test_layers_apply_in_order_file_env_flags(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[sequence]\nflush_interval_s = 0.5\nduration_s = 30\ncompression = "none"\n')
    cfg = load_config(f, env={"EDGE_OMEN_SEQUENCE__DURATION_S": "40"}, overrides=["sequence.keyframe_hz=10"])
    assert (cfg.sequence.flush_interval_s, cfg.sequence.duration_s, cfg.sequence.keyframe_hz) == (0.5, 40.0, 10.0)
    assert cfg.sequence.compression == "none"
    cfg = load_config(f, env={"EDGE_OMEN_SEQUENCE__DURATION_S": "40"}, overrides=["sequence.duration_s=50"])
    assert cfg.sequence.duration_s == 50.0


def test_config_file_from_environment(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[log]\nlevel = 'debug'\n")
    assert load_config(env={"EDGE_OMEN_CONFIG": str(f)}).log.level == "debug"


@pytest.mark.parametrize("text, message", [
    ("[sequence]\nflush_interval = 1\n", r"unknown key sequence.flush_interval .*accepts: keyframe_hz"),
    ("[sequense]\n", r"unknown config section \[sequense\]"),
    ("[sequence]\nkeyframe_hz = 'fast'\n", r"sequence.keyframe_hz = 'fast' is invalid .*a number"),
    ("[sequence]\nkeyframe_hz = 0\n", r"sequence.keyframe_hz = 0 is invalid .*in \[0.1, 100.0\]"),
    ("[sequence]\nchunk_bytes = 1.5\n", r"sequence.chunk_bytes = 1.5 is invalid .*\(int\)"),
    ("[sequence]\ncompression = 'lz4'\n", r"compression = 'lz4' is invalid .*one of 'zstd', 'none'"),
    ("[sequence]\ncompression = true\n", r"compression = True is invalid"),
    # TOML has types: a quoted number or flag is a mistake there, though the environment's text is parsed
    ("[sequence]\nkeyframe_hz = '2'\n", r"sequence.keyframe_hz = '2' is invalid .*a number"),
    ("[daemon]\nrequire_park_gear = 'true'\n", r"daemon.require_park_gear = 'true' is invalid .*true or false"),
    ("sequence = 3\n", r"must be a \[section\] table"),
    ("[sequence\n", r"is not valid TOML"),
])
def test_bad_files_name_key_value_and_what_is_accepted(tmp_path, text, message):
    f = tmp_path / "c.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_config(f, env={})


def test_bad_environment_and_flags():
    with pytest.raises(ConfigError, match="environment: sequence.duration_s = 'x'"):
        load_config(env={"EDGE_OMEN_SEQUENCE__DURATION_S": "x"})
    with pytest.raises(ConfigError, match="not of the form EDGE_OMEN_SECTION__KEY"):
        load_config(env={"EDGE_OMEN_DURATION": "3"})
    # the devkit's interpreter variable is the nuScenes tools', not a config key
    assert load_config(env={"EDGE_OMEN_NUSCENES_PYTHON": "/opt/nus/bin/python"}) == load_config(env={})
    with pytest.raises(ConfigError, match="not of the form section.key=value"):
        load_config(env={}, overrides=["duration=3"])
    with pytest.raises(ConfigError, match="a finite number"):
        load_config(env={}, overrides=["sequence.duration_s=nan"])
    assert load_config(env={"EDGE_OMEN_DAEMON__REQUIRE_PARK_GEAR": "no"}, overrides=["sequence.keyframe_hz=4"]) \
        == load_config(env={}, overrides=["daemon.require_park_gear=false", "sequence.keyframe_hz=4.0"])
    with pytest.raises(ConfigError, match="config file not found"):
        load_config("/nonexistent.toml", env={})
    with pytest.raises(ConfigError, match=r"/nonexistent.toml \(from \$EDGE_OMEN_CONFIG\)") as e:
        load_config(env={"EDGE_OMEN_CONFIG": "/nonexistent.toml"})
    assert e.value.hint == "set $EDGE_OMEN_CONFIG to an existing file, or unset it"
    with pytest.raises(ConfigError, match="cannot read config file .*: Is a directory"):
        load_config(Path(__file__).parent, env={})


def test_cameras_are_an_array_of_tables(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("""
[record]
source = "sensors"
[[record.cameras]]
name = "CAM_FRONT"
source = "v4l2:/dev/video0"
width = 1600
height = 900
K = [1266.4, 0, 816.3, 0, 1266.4, 491.5, 0, 0, 1]
translation = [1.7, 0.0, 1.5]
[[record.cameras]]
name = "CAM_BACK"
source = "file:back.mp4"
width = 1600
height = 900
K = [800, 0, 800, 0, 800, 450, 0, 0, 1]
translation = [-1.0, 0.0, 1.5]
yaw_deg = 180
""")
    cams = load_config(f, env={}).record.cameras
    assert [c.name for c in cams] == ["CAM_FRONT", "CAM_BACK"]
    assert cams[0].K[0] == 1266.4 and isinstance(cams[0].K[1], float) and cams[1].yaw_deg == 180.0


@pytest.mark.parametrize("extra, message", [
    ("K = [1, 2, 3]", r"record.cameras\[0\].K = \[1, 2, 3\] is invalid .*exactly 9 numbers"),
    ("K = [1, 0, 0, 0, 1, 0, 0, 0, 'x']", r"a list of numbers \(float\)"),
    ("lens = 'wide'", r"unknown key record.cameras\[0\].lens"),
])
def test_bad_camera_tables(tmp_path, extra, message):
    base = {"K": "K = [1, 0, 0, 0, 1, 0, 0, 0, 1]"}
    lines = ["[[record.cameras]]", 'name = "C"', 'source = "file:x"', "width = 4", "height = 4",
             "translation = [0, 0, 0]"]
    lines.append(extra if extra.startswith("K") else base["K"])
    if not extra.startswith("K"):
        lines.append(extra)
    f = tmp_path / "c.toml"
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(ConfigError, match=message):
        load_config(f, env={})


def test_camera_table_missing_required_keys(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[[record.cameras]]\nname = "C"\n')
    with pytest.raises(ConfigError, match=r"record.cameras\[0\] lacks source, width, height, K, translation"):
        load_config(f, env={})
