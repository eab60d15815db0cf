"""The pure core of the `ros2` stand-in's verbs: message <-> YAML, rates, parameter values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from rccmarl_common import cli_core as cli


def _make(name):
    import importlib
    module, cls = cli.split_type_name(name, "msg")
    return getattr(importlib.import_module(module), cls)()


def test_message_to_yaml_keeps_field_order_and_types():
    from rccmarl_msgs.msg import StepInfo

    msg = StepInfo(episode=2, tick=7, scenario="S2", seed=-1, vehicle_ids=[1, 2, 3],
                   reward=[0.5, -1.0, 2.0], done=[False, True, False], episode_done=True)
    msg.header.frame_id = "map"
    msg.header.stamp.sec = 12
    text = cli.to_yaml(cli.to_plain(msg))
    assert text.splitlines()[:5] == ["header:", "  stamp:", "    sec: 12", "    nanosec: 0",
                                     "  frame_id: map"]
    back = yaml.safe_load(text)
    assert list(back)[:4] == ["header", "episode", "tick", "scenario"]
    assert back["vehicle_ids"] == [1, 2, 3] and back["reward"] == [0.5, -1.0, 2.0]
    assert back["done"] == [False, True, False] and back["episode_done"] is True
    assert back["seed"] == -1 and back["scenario"] == "S2"


def test_long_arrays_and_strings_are_truncated_unless_asked():
    from sensor_msgs.msg import Image

    img = Image(height=80, width=160, encoding="rgb8", step=480,
                data=np.arange(80 * 480, dtype=np.uint8).tobytes())
    short = cli.to_plain(img)
    assert len(short["data"]) == 129 and short["data"][-1] == "..." and short["data"][1] == 1
    assert len(cli.to_plain(img, truncate_length=None)["data"]) == 38400
    assert cli.to_plain(img, no_arr=True)["data"] == "<sequence type: uint8, length: 38400>"
    assert cli.to_plain("x" * 10, truncate_length=4) == "xxxx..."
    assert cli.to_plain(img, no_str=True)["encoding"] == "<string length: <4>>"


def test_fixed_arrays_convert_and_fill_with_their_length_checked():
    from sensor_msgs.msg import CameraInfo

    msg = CameraInfo()
    cli.fill_message(msg, {"k": [1, 0, 80, 0, 1, 40, 0, 0, 1], "d": [0.1, 0.0]}, _make)
    plain = cli.to_plain(msg)
    assert plain["k"] == [1.0, 0.0, 80.0, 0.0, 1.0, 40.0, 0.0, 0.0, 1.0]
    assert plain["d"] == [0.1, 0.0]
    assert cli.to_plain(msg, no_arr=True)["k"] == "<array type: double, length: 9>"
    with pytest.raises(cli.CliError, match=r"field 'k' \(double\[9\]\) needs 9 elements, got 2"):
        cli.fill_message(CameraInfo(), {"k": [1, 2]}, _make)


def test_non_finite_floats_survive_yaml():
    plain = cli.to_plain([math.nan, math.inf], field_type="sequence<float>")
    back = yaml.safe_load(cli.to_yaml(plain))
    assert math.isnan(back[0]) and back[1] == math.inf


def test_get_field_walks_nested_fields_and_names_a_bad_one():
    from rccmarl_msgs.msg import VehicleState

    msg = VehicleState()
    msg.header.stamp.sec = 5
    assert cli.get_field(msg, "header.stamp.sec") == (5, "int32")
    with pytest.raises(cli.CliError, match="'nope' is not a field of Header"):
        cli.get_field(msg, "header.nope")


def test_fill_message_sets_typed_fields_and_rejects_bad_ones():
    from rccmarl_msgs.msg import StepInfo
    from rccmarl_msgs.srv import ResetEpisode

    req = ResetEpisode.Request()
    cli.fill_message(req, cli.parse_yaml_mapping("{scenario: S2, seed: 42}", "request"), _make)
    assert (req.scenario, req.seed) == ("S2", 42)
    info = StepInfo()
    cli.fill_message(info, {"header": {"frame_id": "map", "stamp": {"sec": 3}},
                            "reward": [1, 0.5], "p_tot_system": 1}, _make)
    assert info.header.frame_id == "map" and info.header.stamp.sec == 3
    assert list(info.reward) == [1.0, 0.5] and info.p_tot_system == 1.0
    with pytest.raises(cli.CliError, match="field 'scenaro' does not exist in "
                       r"ResetEpisode_Request \(fields: scenario, seed\)"):
        cli.fill_message(ResetEpisode.Request(), {"scenaro": "S1"}, _make)
    with pytest.raises(cli.CliError,
                       match=r"field 'seed' \(int64\) must be an integer, got 'abc'"):
        cli.fill_message(ResetEpisode.Request(), {"seed": "abc"}, _make)
    with pytest.raises(cli.CliError, match=r"field 'episode' \(uint32\) must be in \[0, "):
        cli.fill_message(StepInfo(), {"episode": -1}, _make)
    with pytest.raises(cli.CliError, match=r"field 'done\[1\]' \(boolean\) must be true or false"):
        cli.fill_message(StepInfo(), {"done": [True, 3]}, _make)
    with pytest.raises(cli.CliError, match="field 'header.stamp' is a builtin_interfaces/Time "
                       "message: give a mapping"):
        cli.fill_message(StepInfo(), {"header": {"stamp": 4}}, _make)


def test_yaml_mapping_errors_are_one_line():
    assert cli.parse_yaml_mapping("", "request") == {}
    assert cli.parse_yaml_mapping("{}", "request") == {}
    with pytest.raises(cli.CliError, match="must be a YAML mapping"):
        cli.parse_yaml_mapping("[1, 2]", "request")
    with pytest.raises(cli.CliError, match="is not valid YAML") as err:
        cli.parse_yaml_mapping("{seed: [1", "request")
    assert "\n" not in str(err.value)


def test_type_names():
    assert cli.split_type_name("rccmarl_msgs/srv/ResetEpisode", "srv") == ("rccmarl_msgs.srv",
                                                                          "ResetEpisode")
    assert cli.split_type_name("std_msgs/Header", "msg") == ("std_msgs.msg", "Header")
    with pytest.raises(cli.CliError, match="expected <package>/msg/<Type>"):
        cli.split_type_name("rccmarl_msgs/srv/ResetEpisode", "msg")


def test_rate_window_matches_a_hand_computed_case():
    window = cli.RateWindow(window=4)
    assert window.stats() is None
    for t in [0.0, 0.1, 0.3, 0.4, 0.5]:  # the window keeps the last 4: gaps 0.2, 0.1, 0.1
        window.add(t)
    stats = window.stats()
    assert stats is not None and stats.window == 4
    assert stats.rate_hz == pytest.approx(3 / 0.4)
    assert (stats.min_s, stats.max_s) == pytest.approx((0.1, 0.2))
    mean = 0.4 / 3
    assert stats.std_s == pytest.approx(math.sqrt(((0.2 - mean) ** 2 + 2 * (0.1 - mean) ** 2)
                                                  / 3))
    assert stats.text() == ("average rate: 7.500\n\tmin: 0.100s max: 0.200s std dev: "
                            f"{stats.std_s:.5f}s window: 4")
    with pytest.raises(cli.CliError):
        cli.RateWindow(window=1)


def test_parameter_values_are_typed_as_ros2_param_set_does():
    assert cli.parse_parameter_value("true") is True
    assert cli.parse_parameter_value("3") == 3 and isinstance(cli.parse_parameter_value("3"), int)
    assert cli.parse_parameter_value("0.5") == 0.5
    assert cli.parse_parameter_value("runs/a/ckpt_last.pt") == "runs/a/ckpt_last.pt"
    assert cli.parse_parameter_value("[1, 2]") == [1, 2]
    assert cli.parse_parameter_value("[1, 2.5]") == [1.0, 2.5]
    assert cli.parse_parameter_value("{a: 1}") == "{a: 1}"
    with pytest.raises(cli.CliError, match="mixes types"):
        cli.parse_parameter_value("[1, x]")
    with pytest.raises(cli.CliError, match="empty list"):
        cli.parse_parameter_value("[]")


def test_describe_parameter_prints_ros2_param_get_lines():
    from rcl_interfaces.msg import ParameterType, ParameterValue

    assert cli.describe_parameter(ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                 string_value="a.pt")) == "String value is: a.pt"
    assert cli.describe_parameter(ParameterValue(type=ParameterType.PARAMETER_INTEGER,
                                                 integer_value=2)) == "Integer value is: 2"
    assert cli.describe_parameter(ParameterValue(type=ParameterType.PARAMETER_BOOL,
                                                 bool_value=True), hide_type=True) == "True"
    assert cli.describe_parameter(ParameterValue(type=ParameterType.PARAMETER_INTEGER_ARRAY,
                                                 integer_array_value=[1, 2])) == \
        "Integer values are: [1, 2]"
    assert cli.describe_parameter(ParameterValue()) == "Parameter not set."


def test_subscriber_qos_matches_every_publisher():
    assert cli.qos_for_publishers(["reliable", "best_effort"], ["volatile"]) == ("best_effort",
                                                                                 "volatile")
    assert cli.qos_for_publishers(["reliable"], ["transient_local"]) == ("reliable",
                                                                         "transient_local")
    assert cli.qos_for_publishers(["reliable"], ["transient_local", "volatile"])[1] == "volatile"
    assert cli.qos_for_publishers([], []) == ("reliable", "volatile")


def test_bag_info_from_a_recorded_bags_metadata():
    from pathlib import Path

    bag = Path(__file__).resolve().parents[1] / "fixtures" / "bags" / "tiny_s1"
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())
    text = cli.bag_info_from_metadata(meta, {f.name: f.stat().st_size for f in bag.iterdir()})
    lines = text.splitlines()
    assert lines[0] == "Files:             tiny_s1.mcap"
    assert lines[2] == "Storage id:        mcap"
    assert "Duration:          0.200000000s" in lines
    assert "Messages:          28" in lines
    assert ("Topic information: Topic: /clock | Type: rosgraph_msgs/msg/Clock | Count: 3 | "
            "Serialization Format: cdr") in lines
    assert sum("| Type: sensor_msgs/msg/Image | Count: 2 |" in line for line in lines) == 3
    with pytest.raises(cli.CliError, match="not rosbag2 bag information"):
        cli.bag_info_from_metadata({"something": 1}, {})
