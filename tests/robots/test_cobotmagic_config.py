"""robot.toml: the shipped example parses to the values it states; bad files name the key and the fix."""

import pytest
import tomllib

from tvfdit.config import ConfigError
from tvfdit.robots.cobotmagic.config import EXAMPLE, load_config, parse_config


def example() -> dict:
    return tomllib.loads(EXAMPLE.read_text())


def test_the_shipped_example_parses_to_its_values():
    c = load_config(EXAMPLE)
    assert c.can == {"left_follower": "can_left", "right_follower": "can_right",
                     "left_leader": "can_left_lead", "right_leader": "can_right_lead"}  # fmt: skip
    assert c.home[:7] == (0.0, 0.2, -0.2, 0.0, 0.3, 0.0, 0.5) and len(c.home) == 14
    assert c.homing_speed == 0.5 and c.homing_timeout_s == 20.0
    assert c.gripper["right_leader"].open_um == 70000 and c.gripper["right_leader"].closed_um == 0
    assert c.feedback_timeout_s == 0.1 and c.estop == "hold" and c.speed_percent == 100
    # the camera tables are passed through untouched, in order, for the camera layer
    assert list(c.cameras) == ["cam_high", "cam_left_wrist", "cam_right_wrist"]
    assert c.cameras["cam_high"] == {"source": 0, "policy_name": "top"}


def _error(raw: dict) -> str:
    with pytest.raises(ConfigError) as err:
        parse_config(raw, "robot.toml")
    return str(err.value)


def test_a_missing_port_names_the_key():
    raw = example()
    del raw["can"]["right_leader"]
    assert "can.right_leader is missing" in _error(raw)


def test_an_unknown_key_is_refused_with_a_suggestion():
    raw = example()
    raw["safety"]["feedback_timeout"] = 0.1
    msg = _error(raw)
    assert "unknown key safety.feedback_timeout" in msg and "Did you mean 'feedback_timeout_s'?" in msg


def test_home_pose_outside_the_piper_limits_names_the_joint():
    raw = example()
    raw["home"]["pose"][8] = -0.5  # right arm joint 2: the Piper's range is 0 .. 3.14
    assert "home.pose[8]=-0.5 is outside the Piper's range [0.0, 3.14] for right joint 2" in _error(raw)
    raw["home"]["pose"] = [0.0] * 13
    assert "home.pose has 13 values" in _error(raw)


def test_gripper_calibration_must_open_wider_than_it_closes():
    raw = example()
    raw["gripper"]["left_follower"] = {"open_um": 1000, "closed_um": 20000}
    assert "[gripper.left_follower]" in _error(raw) and "must exceed closed_um" in _error(raw)
    raw["gripper"]["left_follower"] = {"open_um": 90000, "closed_um": 0}
    assert "0..70 mm" in _error(raw)


def test_port_names_twice_or_too_long_are_refused():
    raw = example()
    raw["can"]["right_follower"] = "can_left"
    assert "names a port twice" in _error(raw)
    raw = example()
    raw["can"]["left_leader"] = "can_left_leader_arm"
    assert "at most 15" in _error(raw)


def test_estop_mode_and_speed_are_checked():
    raw = example()
    raw["safety"]["estop"] = "brake"
    assert "safety.estop='brake' must be \"hold\"" in _error(raw)
    raw = example()
    raw["home"]["max_speed"] = 5.0
    assert "home.max_speed=5.0" in _error(raw) and "3 rad/s" in _error(raw)


def test_a_missing_file_points_at_the_example(tmp_path):
    with pytest.raises(ConfigError, match=r"robot\.example\.toml"):
        load_config(tmp_path / "robot.toml")


@pytest.mark.parametrize("value", [True, False, 50.0, "50"])
def test_speed_percent_takes_an_integer_not_a_bool(value):
    raw = example()
    raw["safety"]["speed_percent"] = value
    assert f"safety.speed_percent={value!r} must be an integer in 1..100" in _error(raw)


@pytest.mark.parametrize("key", ["open_um", "closed_um"])
def test_a_bool_is_no_gripper_reading(key):
    raw = example()
    raw["gripper"]["right_leader"][key] = True
    assert f"[gripper.right_leader] gripper {key}=True must be an integer" in _error(raw)


def test_a_missing_gripper_table_or_key_is_an_error_naming_it():
    raw = example()
    del raw["gripper"]
    msg = _error(raw)
    assert msg.startswith("robot.toml: [gripper.left_follower] is missing") and "\n" not in msg
    assert "measure the open and closed positions and write [gripper.left_follower]" in msg
    raw = example()
    del raw["gripper"]["right_leader"]
    assert "[gripper.right_leader] is missing" in _error(raw)
    raw = example()
    del raw["gripper"]["left_leader"]["closed_um"]
    msg = _error(raw)
    assert "gripper.left_leader.closed_um is missing; measure the open and closed positions" in msg


def test_a_config_built_without_calibration_is_refused():
    from tvfdit.robots.cobotmagic.config import CobotMagicConfig

    can = {"left_follower": "a", "right_follower": "b", "left_leader": "c", "right_leader": "d"}
    with pytest.raises(
        ConfigError, match=r"gripper calibration missing for \['left_follower'.*write \[gripper"
    ):
        CobotMagicConfig(can=can, home=(0.0, 0.2, -0.2, 0.0, 0.3, 0.0, 0.5) * 2)


@pytest.mark.parametrize(
    ("table", "key", "limit"),
    [
        ("home", "timeout_s", "3600.0"),
        ("safety", "enable_timeout_s", "60.0"),
        ("safety", "feedback_timeout_s", "1.0"),
    ],
)
@pytest.mark.parametrize("value", [1e300, float("nan"), float("inf"), 0.0, -1.0, True])
def test_every_timeout_is_finite_positive_and_bounded(table, key, limit, value):
    raw = example()
    raw[table][key] = value
    msg = _error(raw)
    assert f"{table}.{key}={value!r} must be a number > 0 and at most {limit}" in msg and "\n" not in msg
