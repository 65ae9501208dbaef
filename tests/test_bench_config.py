"""The bench configuration file: what it accepts, and the errors that name the key."""

import pytest

from hardware.bench_config import ConfigError, load_bench_config

GOOD = """
[arm]
port = "/dev/ttyACM0"
firmware = "coordinate"

[gripper]
name = "g25"

[camera]
serial = "123"

[calibration]
gap = "cal/gap.json"
max_age_days = 7
"""


def test_a_good_file_with_defaults_and_relative_paths(tmp_path):
    p = tmp_path / "bench.toml"
    p.write_text(GOOD)
    c = load_bench_config(p)
    assert (c.port, c.firmware, c.baudrate, c.gripper, c.camera_serial) == ("/dev/ttyACM0", "coordinate", 115200,
                                                                            "G25", "123")
    assert c.gap_calibration == tmp_path / "cal" / "gap.json"
    assert c.force_calibration == tmp_path / "calibrations" / "gripper_force_G25.json"
    assert c.max_calibration_age_days == 7 and c.hand_eye_calibration is None
    assert c.arm_table == {"port": "/dev/ttyACM0", "firmware": "coordinate"}


@pytest.mark.parametrize("text, message", [
    ("[arm]\nfirmware='stock'\n", r"\[arm\] port is required"),
    ("[arm]\nport='x'\nfirmware='beta'\n", "firmware must be one of stock, coordinate"),
    ("[arm]\nport='x'\n[gripper]\nname='G30'\n", "name must be one of G20, G25"),
    ("[arm]\nport='x'\n[camera]\nserail='1'\n", r"\[camera\] has unknown key\(s\) serail"),
    ("[arms]\nport='x'\n", r"unknown section \[arms\]"),
    ("[arm]\nport='x'\n[calibration]\nmax_age_days=-1\n", "max_age_days must be positive"),
    ("[arm\nport='x'\n", "not valid TOML"),
])
def test_bad_files_name_the_problem(tmp_path, text, message):
    p = tmp_path / "bench.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_bench_config(p)


def test_a_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_bench_config(tmp_path / "nope.toml")
