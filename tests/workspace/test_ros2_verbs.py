"""The `ros2` stand-in's graph verbs against live nodes, typed from a shell as the README shows.

One sim (realtime, no cameras rendered) and one agent run for the whole module; each test runs
`ros2 <verb> ...` as a subprocess on their domain and checks ros2cli's output and the effect.
Where a check needs the whole graph (every node discovered), the command runs with its default
``--spin-time`` (3 s), as a user types it: with no daemon, a fresh process learns the graph
from the participants' announcements, every 0.5 s under the project's Fast DDS profile, which
the verbs load (with Fast DDS's 3 s period, a fresh process beside a CPU hog saw the agent
after up to 3.04 s of 24 tries; with the profile, the last node within 1.4 s,
benchmarks/bench_discovery.py). No listing is asked twice.
"""

from __future__ import annotations

import re
import signal
import subprocess
import time

import pytest
import yaml

from harness import RosSystem
from rccmarl_common.processes import publisher

pytestmark = [pytest.mark.system]

#: the listings that must see every node: the default spin time (above)
WHOLE_GRAPH: tuple[str, ...] = ()

SIM = {"mode": "realtime", "rate_hz": 5.0, "start_timeout_s": 0.0, "wait_for_cameras": False,
       "render_images": False, "episodes": 0, "max_ticks": 100000, "scenario": "S1"}


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """The sim and agent 1 on a domain of their own; stopped (and checked) after the module."""
    system = RosSystem(tmp_path_factory.mktemp("ros2_verbs"))  # a private domain of its own
    try:
        sim = system.start("sim_node", "sim", params=SIM)
        agent = system.start("agent_node", "agent", namespace="/vehicle_1",
                             params={"vehicle_id": 1})
        # ready: the agent's control publisher exists only once its checkpoint is loaded
        system.wait_ready([publisher("/sim/step_info", node="/sim"),
                           publisher("/vehicle_1/control", node="/vehicle_1/agent")],
                          timeout_s=60.0, watch=[sim, agent])
        system.wait_for_topic("/sim/step_info")
        system.wait_for_topic("/vehicle_1/control")
        yield system
    finally:
        problems = system.shutdown()
    logs = "\n".join(f"--- {p.name}\n{p.log()[-2000:]}" for p in system.processes)
    assert not problems, "; ".join(problems) + "\n" + logs


def ros2(system: RosSystem, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """``ros2 ARGS`` in a shell on the system's domain."""
    return ros2_all(system, args, timeout=timeout)[0]


def ros2_all(system: RosSystem, *commands: tuple[str, ...], timeout: float = 60
             ) -> list[subprocess.CompletedProcess]:
    """Several independent ``ros2`` commands at once (their discovery waits overlap)."""
    procs = [subprocess.Popen(["ros2", *cmd], env=system.env, cwd=system.workdir, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for cmd in commands]
    outs = []
    for proc in procs:
        stdout, stderr = proc.communicate(timeout=timeout)
        outs.append(subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr))
    return outs


def one_line_error(out: subprocess.CompletedProcess) -> str:
    """The command failed with exit 1 and one line on stderr, no traceback; return it."""
    assert out.returncode == 1, (out.returncode, out.stdout, out.stderr)
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1, \
        out.stderr
    return out.stderr.strip()


def test_node_list(live):
    out, count = ros2_all(live, ("node", "list", *WHOLE_GRAPH),
                          ("node", "list", "--count-nodes", *WHOLE_GRAPH))
    assert out.returncode == 0, out.stderr
    names = out.stdout.splitlines()
    assert {"/sim", "/vehicle_1/agent"} <= set(names) and names == sorted(names)
    assert not any("_ros2cli" in n for n in names), "the command's own node is hidden"
    assert int(count.stdout) >= 2, count.stdout


def test_topic_list(live):
    want = {"/sim/step_info [rccmarl_msgs/msg/StepInfo]",
            "/vehicle_1/control [rccmarl_msgs/msg/VehicleControl]",
            "/vehicle_2/state [rccmarl_msgs/msg/VehicleState]"}
    out = ros2(live, "topic", "list", "-t", *WHOLE_GRAPH)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert want <= set(lines), out.stdout
    assert lines == sorted(lines)


def test_topic_info(live):
    out, verbose, unknown = ros2_all(
        live, ("topic", "info", "/vehicle_1/control", *WHOLE_GRAPH),
        ("topic", "info", "sim/step_info", "--verbose", *WHOLE_GRAPH),  # a relative name
        ("topic", "info", "/nope", "--spin-time", "0.5"))
    assert out.returncode == 0, out.stderr
    subs = live.probe.node.count_subscribers("/vehicle_1/control")
    assert subs >= 1, "the sim subscribes to every vehicle's control"
    want = ["Type: rccmarl_msgs/msg/VehicleControl", "Publisher count: 1",
            f"Subscription count: {subs}"]
    assert out.stdout.splitlines() == want, out.stdout
    verbose_head = ("Type: rccmarl_msgs/msg/StepInfo\nPublisher count: 1\n\n"
                    "Node name: sim\nNode namespace: /\nTopic type: "
                    "rccmarl_msgs/msg/StepInfo\nEndpoint type: PUBLISHER\n"
                    "QoS profile:\n  Reliability: RELIABLE\n")
    assert verbose.stdout.startswith(verbose_head), verbose.stdout
    assert one_line_error(unknown) == "Unknown topic '/nope'"


def test_topic_echo_once(live):
    out, field, bad = ros2_all(
        live, ("topic", "echo", "/sim/step_info", "--once"),
        ("topic", "echo", "/vehicle_1/state", "rccmarl_msgs/msg/VehicleState", "--once",
         "--field", "vehicle_id"),
        ("topic", "echo", "/sim/step_info", "--once", "--field", "nope"))
    assert out.returncode == 0, out.stderr
    assert out.stdout.endswith("---\n")
    msg = yaml.safe_load(out.stdout[: -len("---\n")])
    assert msg["scenario"] == "S1" and msg["vehicle_ids"] == [1, 2, 3]
    assert isinstance(msg["tick"], int) and msg["header"]["frame_id"] == "map"
    assert len(msg["pairwise_risk"]) == 9
    assert field.stdout == "1\n---\n", field.stderr
    assert one_line_error(bad) == "Invalid field 'nope': 'nope' is not a field of StepInfo"


def test_topic_hz(live):
    proc = subprocess.Popen(["ros2", "topic", "hz", "/sim/step_info"], env=live.env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + 30
        rate_line = window_line = ""
        # the first reports average a handful of arrivals, and a late first one (discovery)
        # makes them read high (7.07 for 5 Hz was seen): judge the first window of >= 10
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if line.startswith("average rate:"):
                rate_line, window_line = line, proc.stdout.readline()
                window = re.search(r"window: (\d+)$", window_line)
                if window is None or int(window.group(1)) >= 10:
                    break
        assert rate_line, "no rate printed within 30 s"
        rate = float(rate_line.split(":")[1])
        assert 3.0 < rate < 7.0, rate_line  # the sim ticks at rate_hz 5 (on a busy machine)
        assert re.fullmatch(r"\tmin: \d+\.\d{3}s max: \d+\.\d{3}s std dev: \d+\.\d{5}s "
                            r"window: \d+\n", window_line), window_line
        proc.send_signal(signal.SIGINT)  # Ctrl-C ends it cleanly
        _, err = proc.communicate(timeout=20)
        assert proc.returncode == 0 and "Traceback" not in err, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_service_list_and_the_readme_reset_call(live):
    from rccmarl_msgs.msg import StepInfo

    out, bad = ros2_all(live, ("service", "list", "-t", *WHOLE_GRAPH),
                        ("service", "call", "/sim/reset_episode",
                         "rccmarl_msgs/srv/ResetEpisode", "{seed: abc}"))
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert "/sim/reset_episode [rccmarl_msgs/srv/ResetEpisode]" in lines, out.stdout
    assert "/vehicle_1/reload_checkpoint [rccmarl_msgs/srv/ReloadCheckpoint]" in lines
    assert "/vehicle_1/agent/set_parameters [rcl_interfaces/srv/SetParameters]" in lines
    assert not any("_ros2cli" in line for line in lines)

    infos = live.collect("/sim/step_info", StepInfo)
    live.wait_for_topic("/sim/step_info")
    call = ros2(live, "service", "call", "/sim/reset_episode", "rccmarl_msgs/srv/ResetEpisode",
                "{scenario: S1, seed: 42}")
    assert call.returncode == 0, call.stderr
    assert ("requester: making request: rccmarl_msgs.srv.ResetEpisode_Request(scenario='S1', "
            "seed=42)") in call.stdout
    response = call.stdout.split("response:\n", 1)[1]
    assert response.startswith("rccmarl_msgs.srv.ResetEpisode_Response(success=True, ")
    assert "seed=42)" in response
    after = infos.wait_for(1, timeout_s=30, where=lambda m: m.seed == 42)
    assert after[0].scenario == "S1"
    assert one_line_error(bad) == "field 'seed' (int64) must be an integer, got 'abc'"


def test_the_readme_reload_checkpoint_call(live):
    from agent_node.checkpoint import make_default_checkpoint

    other = live.workdir / "reloaded.pt"
    other_id = make_default_checkpoint(other, seed=5)
    call = ros2(live, "service", "call", "/vehicle_1/reload_checkpoint",
                "rccmarl_msgs/srv/ReloadCheckpoint", f"{{path: '{other}'}}")
    assert call.returncode == 0, call.stderr
    assert (f"ReloadCheckpoint_Response(success=True, message='loaded {other_id}', "
            f"checkpoint_id='{other_id}')") in call.stdout


def test_param_list_get_and_set_at_run_time(live):
    from agent_node.checkpoint import make_default_checkpoint

    listed, everyone, got, fixed, unset, nobody = ros2_all(
        live, ("param", "list", "/vehicle_1/agent"), ("param", "list", *WHOLE_GRAPH),
        ("param", "get", "/vehicle_1/agent", "vehicle_id"),
        ("param", "set", "/vehicle_1/agent", "vehicle_id", "2"),
        ("param", "get", "/vehicle_1/agent", "nope"), ("param", "get", "/nobody", "x"))
    assert listed.returncode == 0, listed.stderr
    names = listed.stdout.splitlines()
    assert {"  checkpoint", "  vehicle_id", "  deterministic"} <= set(names)
    assert names == sorted(names)
    lines = everyone.stdout.splitlines()
    assert "/sim:" in lines and "/vehicle_1/agent:" in lines and "  scenario" in lines
    assert got.stdout == "Integer value is: 1\n", got.stderr
    assert one_line_error(fixed) == "Set parameter failed: vehicle_id can only be set at start"
    assert one_line_error(unset) == "Parameter not set."
    assert one_line_error(nobody) == "Node not found: /nobody"

    # the README's "set `checkpoint` at run time": the agent's parameter callback reloads
    other = live.workdir / "set.pt"
    other_id = make_default_checkpoint(other, seed=11)
    agent = next(p for p in live.processes if p.name == "agent_node_agent")
    done = ros2(live, "param", "set", "/vehicle_1/agent", "checkpoint", str(other))
    assert done.stdout == "Set parameter successful\n", done.stderr
    agent.wait_for_log(f"loaded checkpoint {other_id}")
    now = ros2(live, "param", "get", "/vehicle_1/agent", "checkpoint", "--hide-type")
    assert now.stdout == f"{other}\n"


def test_bag_record_info_and_play(live):
    from rccmarl_msgs.msg import StepInfo

    # a fresh name per attempt: a rerun (tests/conftest.py) finds the last attempt's bag
    bag = live.workdir / f"bag_cli_{time.monotonic_ns()}"
    rec = live.start_command(["ros2", "bag", "record", "-o", str(bag), "/sim/step_info"],
                             name="bag_record")
    rec.wait_for_log("recording into")
    rec.wait_for_log(r"recording /sim/step_info")
    # its subscription may take a moment to match the sim's writer on a busy machine (2 s
    # were seen): record from the recorder's own "ready", not from its start, until the
    # probe has seen four more ticks published
    ticks = live.collect("/sim/step_info", StepInfo)
    rec.wait_for_log("matched every publisher to record: ready")
    ticks.wait_for(len(ticks.snapshot()) + 4, timeout_s=30)
    assert live.stop(rec) == 0
    count = int(re.search(r"^  /sim/step_info +(\d+)$", rec.log(), re.MULTILINE).group(1))
    assert count >= 3

    info = ros2(live, "bag", "info", str(bag))
    assert info.returncode == 0, info.stderr
    assert (f"Topic information: Topic: /sim/step_info | Type: rccmarl_msgs/msg/StepInfo | "
            f"Count: {count} | Serialization Format: cdr") in info.stdout
    assert f"Messages:          {count}\n" in info.stdout

    replayed = live.collect("/replayed/step_info", StepInfo)
    # --delay: the player's own match comes before our reader knows it; in CI a 0.3 s settle
    # was not enough (the first 16 of 35 were lost, three attempts in a row).
    # --wait-for-subscribers: in CI the player's match with this probe took over the default
    # 2 s, three attempts in a row; it returns as soon as the match is there
    play = ros2(live, "bag", "play", str(bag), "--rate", "4", "--delay", "2",
                "--wait-for-subscribers", "20", "--remap",
                "/sim/step_info:=/replayed/step_info")
    assert play.returncode == 0, play.stdout + play.stderr
    assert "starting without subscribers" not in play.stdout + play.stderr
    got = replayed.wait_for(count, timeout_s=20)
    assert len(got) == count and all(m.scenario == "S1" for m in got)
    assert one_line_error(ros2(live, "bag", "info", str(live.workdir / "nope"))).endswith(
        "nope: no such bag")
