"""The replay node: timed pacing scaled by rate, as_fast delivery, topic selection and remap."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_record import Probe, group, msg_class, probe, reliable_qos, start_node  # noqa: F401

from rccmarl_common.processes import ProcessGroup
from trainer.bags import bagio
from trainer.bags.bagio import BagWriter

pytestmark = pytest.mark.system


def make_state_bag(path: Path, count: int, period_ns: int, with_clock: bool = True) -> None:
    """``count`` VehicleState messages on /vehicle_1/state (+ /clock) ``period_ns`` apart."""
    store = bagio.typestore()
    with BagWriter(path) as bag:
        for i in range(count):
            stamp = 1_000_000_000 + i * period_ns
            if with_clock:
                bag.write("/clock", bagio.make_clock(store, stamp), stamp)
            state = store.types[bagio.T_STATE](
                header=bagio._header(store, stamp, "world"), vehicle_id=1, episode=0, tick=i,
                throttle=0.5, velocity_mps=1.0, steer=0.0, center_offset_m=0.0,
                heading_error_rad=0.0, x_m=float(i), y_m=0.0, yaw_rad=0.0, length_m=4.0,
                width_m=2.0, goal_x_m=0.0, goal_y_m=0.0, distance_to_goal_m=0.0,
                route_progress=0.0, status=0, done=False, auth_tag=np.zeros(0, np.uint8))
            bag.write("/vehicle_1/state", state, stamp)


def collect(probe: Probe, topic: str, type_name: str) -> list[tuple[float, Any]]:
    """Subscribe the probe; arrivals are (monotonic time, message)."""
    got: list[tuple[float, Any]] = []
    probe.node.create_subscription(msg_class(type_name), topic,
                                   lambda m: got.append((time.monotonic(), m)),
                                   reliable_qos(1000))
    return got


def test_timed_replay_follows_bag_timing_scaled_by_rate(group: ProcessGroup, probe: Probe,
                                                        tmp_path: Path) -> None:
    make_state_bag(tmp_path / "bag", 10, 100_000_000)  # 10 messages at 10 Hz
    got = collect(probe, "/vehicle_1/state", bagio.T_STATE)
    clocks = collect(probe, "/clock", bagio.T_CLOCK)
    proc = start_node(group, "trainer.replay", {"bag": str(tmp_path / "bag"), "rate": 2.0,
                                                "wait_for_subscribers_s": 15.0}, "replay")
    assert group.wait_exit(proc, 30.0) == 0, proc.log()
    time.sleep(0.2)
    assert [m.tick for _, m in got] == list(range(10)), proc.log()
    spread = got[-1][0] - got[0][0]
    assert 0.35 < spread < 0.65, spread  # 0.9 s of bag time at rate 2 = 0.45 s
    assert len(clocks) == 10  # /clock from the bag, for use_sim_time nodes
    assert "replayed 20 messages" in proc.log()


def test_as_fast_delivers_all_with_selection_and_remap(group: ProcessGroup, probe: Probe,
                                                       tmp_path: Path) -> None:
    make_state_bag(tmp_path / "bag", 300, 100_000_000)  # 30 s of bag time
    got = collect(probe, "/replayed/state", bagio.T_STATE)
    clocks = collect(probe, "/clock", bagio.T_CLOCK)
    start = time.monotonic()
    proc = start_node(group, "trainer.replay", {
        "bag": str(tmp_path / "bag"), "mode": "as_fast", "topics": ["/vehicle_*/state"],
        "remap": ["/vehicle_1/state=/replayed/state", "'/vehicle_2/x:=/y'"],
        "wait_for_subscribers_s": 15.0,
    }, "replay")
    assert group.wait_exit(proc, 30.0) == 0, proc.log()
    time.sleep(0.2)
    assert time.monotonic() - start < 15.0
    assert [m.tick for _, m in got] == list(range(300)), proc.log()
    assert not clocks  # /clock not selected
    assert "/replayed/state" in proc.log()


@pytest.mark.parametrize("params, expect", [
    ({"bag": "nope"}, "does not exist"),
    ({"bag": "bag", "mode": "bogus"}, "must be 'timed' or 'as_fast'"),
    ({"bag": "bag", "rate": 0.0}, "rate=0.0 must be > 0"),
    ({"bag": "bag", "delay_s": -1.0}, "delay_s=-1.0 must be in [0, 3600] seconds"),
    ({"bag": "bag", "remap": ["/a"]}, "must be '/from:=/to'"),
    ({"bag": "bag", "topics": ["/nothing"]}, "none of its topics"),
])
def test_bad_inputs_stop_at_start(group: ProcessGroup, tmp_path: Path, params: dict[str, Any],
                                  expect: str) -> None:
    make_state_bag(tmp_path / "bag", 2, 100_000_000)
    proc = start_node(group, "trainer.replay", params, "replay")
    assert group.wait_exit(proc, 20.0) == 2
    assert expect in proc.log(), proc.log()
