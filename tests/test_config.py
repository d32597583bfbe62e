import os
from pathlib import Path

import pytest

from edge_omen.config import Config, load_config
from edge_omen.errors import ConfigError


def refused(tmp_path, text, message, env=None, overrides=()):
    """Load `text` as c.toml; it must be refused with a ConfigError matching `message` (returned)."""
    f = tmp_path / "c.toml"
    f.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(ConfigError, match=message) as e:
        load_config(f, env=env or {}, overrides=list(overrides))
    return e.value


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
    ("[daemon]\ntrainer_device = 'gpu'\n", r"daemon.trainer_device 'gpu' is not a device .*auto, cpu, cuda or cuda:N"),
])
def test_bad_files_name_key_value_and_what_is_accepted(tmp_path, text, message):
    refused(tmp_path, text, message)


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
    refused(tmp_path, "\n".join(lines) + "\n", message)


def test_camera_table_missing_required_keys(tmp_path):
    refused(tmp_path, '[[record.cameras]]\nname = "C"\n',
            r"record.cameras\[0\] lacks source, width, height, K, translation")


@pytest.mark.parametrize("text, message", [
    ("[sequence]\nkeyframe_hz = [1, 2]\n",
     r"sequence.keyframe_hz = \[1, 2\] is invalid \(expected a number \(float\), got a list\)"),
    ("[sequence]\nkeyframe_hz = {a = 1}\n", r"keyframe_hz = \{'a': 1\} is invalid .*a number \(float\), got a table"),
    ("[sequence]\nkeyframe_hz = 1979-05-27\n", r"keyframe_hz = 1979-05-27 is invalid .*\(float\), got a date\)"),
    ("[sequence]\nduration_s = 1979-05-27T07:32:00\n", r"= 1979-05-27T07:32:00 is invalid .*got a date-time"),
    ("[sequence]\nchunk_bytes = [4096]\n", r"sequence.chunk_bytes = \[4096\] is invalid .*\(int\), got a list"),
    ("[sequence]\ncompression = ['zstd']\n", r"compression = \['zstd'\] is invalid .*'none', got a list"),
    ("[store]\nroot = {a = 1}\n", r"store.root = \{'a': 1\} is invalid .*a path, got a table"),
    ("[can]\ndbc = 07:32:00\n", r"can.dbc = 07:32:00 is invalid .*a string, got a time"),
    ("[daemon]\nrequire_park_gear = 1\n", r"daemon.require_park_gear = 1 is invalid .*true or false, got an integer"),
    ("[record]\ncameras = 3\n", r"record.cameras = 3 is invalid .*list of tables .*got an integer"),
])
def test_wrong_typed_toml_values_name_what_was_given(tmp_path, text, message):
    assert refused(tmp_path, text, message).exit_code == 78


HUGE = "9" * 400


@pytest.mark.parametrize("text, overrides, env, message", [
    (f"[sequence]\nkeyframe_hz = {HUGE}\n", [], {}, r"c.toml: sequence.keyframe_hz = 9{40}\.\.\. \(400 characters\) "
                                                     r"is too large \(expected a value in \[0.1, 100.0\]\)"),
    (f"[store]\nquota_bytes = {HUGE}\n", [], {}, r"c.toml: store.quota_bytes = 9+\.\.\. .* is too large "
                                                 r"\(expected a value in \[1, 9223372036854775807\]\)"),
    (f"[store]\nfree_low_bytes = -{HUGE}\n", [], {}, r"store.free_low_bytes = -9+\.\.\. .* is too small"),
    ("", [f"store.quota_bytes={HUGE}"], {}, r"--set: store.quota_bytes = '9+\.\.\. .* is too large"),
    ("", ["store.quota_bytes=" + "9" * 5000], {}, r"--set: store.quota_bytes = '9+\.\.\. .* is too large"),
    ("", [f"sequence.keyframe_hz={HUGE}"], {}, r"--set: sequence.keyframe_hz = .* is too large"),
    ("", ["sequence.keyframe_hz=1e400"], {}, r"--set: sequence.keyframe_hz = '1e400' is too large"),
    ("", [], {"EDGE_OMEN_STORE__QUOTA_BYTES": HUGE}, r"environment: store.quota_bytes = .* is too large"),
    ("", [], {"EDGE_OMEN_DAEMON__HOLD_S": HUGE}, r"environment: daemon.hold_s = .* is too large"),
    ("[store]\nquota_bytes = " + "9" * 5000 + "\n", [], {},
     r"c.toml: a number in it is too large \(over 4300 digits\)"),
])
def test_huge_numbers_are_too_large_not_an_overflow(tmp_path, text, overrides, env, message):
    refused(tmp_path, text, message, env, overrides)


def test_a_spelled_out_infinity_is_not_finite_rather_than_too_large():
    with pytest.raises(ConfigError, match=r"sequence.keyframe_hz = 'inf' is invalid \(expected a finite number\)"):
        load_config(env={}, overrides=["sequence.keyframe_hz=inf"])


CAMERA = ['[[record.cameras]]', 'name = "C"', 'source = "file:x"', "translation = [0, 0, 0]"]


@pytest.mark.parametrize("lines, message", [
    (["width = 4", "height = 4", f"K = [{HUGE}, 0, 0, 0, 1, 0, 0, 0, 1]"],
     r"record.cameras\[0\].K\[0\] = 9+\.\.\. .* is too large"),
    (["width = 4", "height = 4", "K = [1, 0, 0, 0, 1, 0, 0, 0, [1]]"],
     r"record.cameras\[0\].K = .* is invalid \(expected a list of numbers \(float\), got a list at \[8\]\)"),
    (["width = -5", "height = 4", "K = [1, 0, 0, 0, 1, 0, 0, 0, 1]"],
     r"record.cameras\[0\].width = -5 is invalid \(expected a value in \[1, 65535\]\)"),
    (["width = 4", "height = 0", "K = [1, 0, 0, 0, 1, 0, 0, 0, 1]"],
     r"record.cameras\[0\].height = 0 is invalid \(expected a value in \[1, 65535\]\)"),
    (["width = 4.5", "height = 4", "K = [1, 0, 0, 0, 1, 0, 0, 0, 1]"],
     r"record.cameras\[0\].width = 4.5 is invalid \(expected a number \(int\), got a float\)"),
])
def test_camera_sizes_and_intrinsics_are_checked(tmp_path, lines, message):
    refused(tmp_path, "\n".join(CAMERA + lines) + "\n", message)


def test_nul_bytes_in_paths_and_names_are_refused(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[store]\nroot = "/tmp/a\\u0000b"\n')
    with pytest.raises(ConfigError, match=r"c.toml: store.root = '/tmp/a\\x00b' contains a NUL byte"):
        load_config(f, env={})
    with pytest.raises(ConfigError, match=r"--set: store.root = '/tmp/a\\x00b' contains a NUL byte"):
        load_config(env={}, overrides=["store.root=/tmp/a\0b"])
    with pytest.raises(ConfigError, match=r"--set: can.dbc = .* contains a NUL byte"):
        load_config(env={}, overrides=["can.dbc=a\0.dbc"])
    with pytest.raises(ConfigError, match=r"config file name '/tmp/a\\x00b' contains a NUL byte"):
        load_config("/tmp/a\0b", env={})


def test_a_byte_order_mark_is_accepted(tmp_path):
    f = tmp_path / "c.toml"
    f.write_bytes(b'\xef\xbb\xbf[log]\nlevel = "debug"\n')
    assert load_config(f, env={}).log.level == "debug"


def test_text_that_is_not_utf8_is_named(tmp_path):
    refused(tmp_path, b'[log]\nlevel = "\xff"\n',
            r"c.toml is not valid TOML: not UTF-8 text \(at byte offset 15\) \(save")


def test_deeply_nested_toml_is_invalid_not_a_recursion_error(tmp_path):
    refused(tmp_path, "[sequence]\nkeyframe_hz = " + "[" * 5000 + "\n",
            r"c.toml is not valid TOML: its arrays or tables nest too deeply")


def test_config_path_must_be_a_regular_file(tmp_path):
    with pytest.raises(ConfigError, match=r"config file /dev/zero is not a regular file") as e:
        load_config("/dev/zero", env={})
    assert e.value.exit_code == 78
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(ConfigError, match=r"config file .*fifo is not a regular file"):
        load_config(fifo, env={})  # without O_NONBLOCK this blocks for a writer
    with pytest.raises(ConfigError, match=r"cannot read config file .*: Is a directory"):
        load_config(tmp_path, env={})
    big = tmp_path / "big.toml"
    big.write_text("# padding\n" * 200_000)
    with pytest.raises(ConfigError, match=r"config file .*big.toml is larger than 1024 KiB"):
        load_config(big, env={})


@pytest.mark.parametrize("text", [
    "[sequence]\nkeyframe_hz = [1, 2]\n",
    f"[store]\nquota_bytes = {HUGE}\n",
    '[store]\nroot = "/tmp/a\\u0000b"\n',
])
def test_the_cli_prints_one_line_and_exits_78(tmp_path, capsys, monkeypatch, text):
    from edge_omen.cli import main

    monkeypatch.delenv("EDGE_OMEN_CONFIG", raising=False)
    f = tmp_path / "c.toml"
    f.write_text(text)
    assert main(["--config", str(f), "config"]) == 78
    err = capsys.readouterr().err
    assert err.startswith("edge-omen: error: ") and err.count("\n") == 1 and "Traceback" not in err
