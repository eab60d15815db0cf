"""The wire contract (rccmarl_common.contract) is pure, self-consistent, and what the generated
messages and the nodes' helpers use."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rccmarl_common import contract as wire

REPO = Path(__file__).resolve().parents[2]


def test_importing_the_contract_loads_no_ros():
    code = ("import sys; import rccmarl_common.contract; "
            "bad = [m for m in sys.modules if m.startswith(('rclpy', 'rccmarl_msgs', "
            "'sensor_msgs'))]; print(bad); raise SystemExit(1 if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr


def test_topic_names_and_types():
    assert wire.vehicle_topic(2, wire.LEAF_STATE) == "/vehicle_2/state"
    assert wire.vehicle_namespace(3) == "/vehicle_3"
    assert wire.parse_vehicle_topic("/vehicle_12/camera/image_raw") == (12, wire.LEAF_IMAGE)
    assert wire.parse_vehicle_topic("/sim/step_info") is None
    assert wire.expected_type("/vehicle_1/control") == wire.T_CONTROL
    assert wire.expected_type(wire.TOPIC_TRAFFIC) == wire.T_TRAFFIC
    assert wire.expected_type("/foreign") is None
    assert wire.is_rccmarl_topic("/attacker/report") and not wire.is_rccmarl_topic("/clock")
    assert wire.RECORDER_PENDING.startswith(wire.GRAPH_MARKER_PREFIX)


def test_image_codec_round_trip_and_one_line_errors():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (wire.IMAGE_HEIGHT_PX, wire.IMAGE_WIDTH_PX, 3), np.uint8)
    fields = wire.encode_image(image)
    assert (fields.encoding, fields.step, fields.is_bigendian) == ("rgb8", 480, 0)
    np.testing.assert_array_equal(wire.decode_image(fields), image)
    bad = [(dict(encoding="bgr8"), "encoding is 'bgr8'"),
           (dict(width=80), "image is 80x80"),
           (dict(step=100), "shorter than a row"),
           (dict(data=fields.data[:-1]), "data bytes")]
    for change, text in bad:
        msg = wire.ImageFields(**{**fields.__dict__, **change})
        with pytest.raises(wire.ImageError, match=text):
            wire.decode_image(msg)
    with pytest.raises(wire.ImageError, match="uint8"):
        wire.encode_image(image.astype(np.float32))


def test_raw_and_command_are_inverse_and_the_model_uses_them():
    import torch

    from agent_node.model import command_to_raw, raw_to_command

    raw = torch.tensor([[0.0, 0.0], [0.5, 0.5], [1.0, 1.0], [0.25, 0.75]])
    steer, throttle = raw_to_command(raw)
    assert steer.tolist() == [-1.0, 0.0, 1.0, -0.5] and throttle.tolist() == raw[:, 1].tolist()
    assert torch.equal(command_to_raw(steer, throttle), raw)
    assert wire.raw_to_command(0.25, 0.75) == (-0.5, 0.75)
    assert wire.command_to_raw(-0.5, 0.75) == (0.25, 0.75)


def test_status_values_are_the_messages_and_the_cores():
    from rccmarl_msgs.msg import VehicleState
    from sim_node.core.reward import Status

    assert Status is wire.Status
    for s in wire.Status:
        assert getattr(VehicleState, f"STATUS_{s.name}") == int(s)


def test_qos_profile_of_the_spec():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy

    qos = wire.rclpy_qos()
    assert (qos.depth, qos.reliability, qos.durability, qos.history) == (
        wire.QOS.depth, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE,
        HistoryPolicy.KEEP_LAST)
    assert wire.rclpy_qos(wire.RELAY_QOS).depth == wire.RELAY_QOS.depth
    assert wire.rclpy_qos(best_effort=True).reliability == ReliabilityPolicy.BEST_EFFORT
    assert wire.rclpy_qos(keep_all=True).history == HistoryPolicy.KEEP_ALL


def test_bags_offer_the_live_qos():
    from trainer.bags.bagio import LIVE_QOS

    assert LIVE_QOS.depth == wire.QOS.depth
