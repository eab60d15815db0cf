"""README.md's by-hand sections, run in order as a new user types them.

The five commands of "A full episode by hand" (with the sim line the README gives to keep the
graph up, ``-p episodes:=0``), then every command of "Looking at the running graph", top to
bottom, each in a shell on the graph's private domain (a run of commands that only read the
graph, listings and ``param get``, is started at once; the others one by one, in order).
Paths the README names relative to the checkout (``models/...``, ``agent_node/...``) are the
checkout's; the bags it writes go to the test's folder. Commands the README says to stop with
Ctrl-C (``topic hz``, ``bag record``) get a SIGINT once their output shows they did their work
(a rate printed; the recorder ready and three more ticks published).

Besides each command's exit status it checks what a newcomer tripped over (issue 34): the
graph listings see every node, ``param get ... checkpoint`` names the file in use (the shipped
default, then each reload's), ``reload_all`` moves every agent at once, a neighbour on another
checkpoint is told once and then counted (not a warning per tick), no node prints pybullet's
``argv[0]=`` line, and the sim stops without a "not acknowledged" warning.
"""

from __future__ import annotations

import re
import shlex
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from harness import RosSystem
from rccmarl_common.processes import publisher

pytestmark = [pytest.mark.system, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[2]
README = (REPO / "README.md").read_text(encoding="utf8")
#: commands the README says to stop with Ctrl-C, and what each prints once it has done its
#: work (then it gets the SIGINT): a rate, or the recorder matched to every publisher
INTERRUPT_WHEN = {("topic", "hz"): "average rate:",
                  ("bag", "record"): "matched every publisher to record: ready"}


def section_blocks(title: str) -> list[list[str]]:
    """The bash blocks of README section ``## title``, each as its command lines (comments
    dropped)."""
    body = README.split(f"## {title}\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```bash\n(.*?)```", body, re.S)
    return [[line for line in (_strip_comment(raw) for raw in block.splitlines()) if line]
            for block in blocks]


def _strip_comment(line: str) -> str:
    words = shlex.split(line, comments=True)
    return shlex.join(words) if words else ""


def localise(command: str, bags: Path) -> list[str]:
    """The command's words with checkout-relative paths made absolute and ``bags/`` moved to
    the test's folder."""
    out = []
    for word in shlex.split(command):
        if word.startswith("output:=bags/"):
            word = "output:=" + str(bags / word.split("bags/", 1)[1])
        elif word.startswith("bags/"):
            word = str(bags / word[len("bags/"):])
        elif "/" in word and (REPO / word).exists():
            word = str(REPO / word)
        out.append(word)
    return out


def test_the_readme_by_hand_sections_in_order(tmp_path):
    episode, keep_up = section_blocks("A full episode by hand")[:2]
    assert len(episode) == 5 and "episodes:=0" in keep_up[0], "the README's by-hand commands"
    starts = [episode[0], keep_up[0], *episode[2:]]  # the sim kept up, as the README offers
    walk = section_blocks("Looking at the running graph")[0]
    bags = tmp_path / "bags"
    system = RosSystem(tmp_path / "graph")
    problems: list[str] = []
    try:
        names = ["recorder", "sim", "agent1", "agent2", "agent3"]
        procs = {n: system.start_command(localise(c, bags), name=n)
                 for n, c in zip(names, starts)}
        from rccmarl_msgs.msg import StepInfo

        ticks = system.collect("/sim/step_info", StepInfo)
        system.wait_ready([publisher("/sim/step_info", node="/sim")], timeout_s=120.0,
                          watch=list(procs.values()))
        ticks.wait_for(1, timeout_s=120)  # every agent is up: the episodes run
        outputs: list[subprocess.CompletedProcess[str]] = []
        for group in _reading_groups(walk):  # a run of commands that only read, at once
            outputs += _run_all(system, [localise(c, bags) for c in group], ticks.snapshot)
        for command, out in zip(walk, outputs):
            assert out.returncode in (0, 130) and "Traceback" not in out.stderr, (
                f"{command}: exit {out.returncode}\n{out.stdout[-2000:]}\n{out.stderr[-2000:]}")
        by_command = dict(zip(walk, outputs))

        nodes = by_command["ros2 node list"].stdout.split()
        assert {"/sim", "/recorder", "/vehicle_1/agent", "/vehicle_2/agent",
                "/vehicle_3/agent"} <= set(nodes), nodes
        checkpoint = by_command["ros2 param get /vehicle_1/agent checkpoint"].stdout
        assert re.fullmatch(r"String value is: \S+/agent_node/data/default\.pt\n", checkpoint), \
            checkpoint
        reloads = [out.stdout for c, out in by_command.items() if "reload_all" in c]
        assert len(reloads) == 2
        for text in reloads:
            assert sorted(re.findall(r"^(/vehicle_\d)/reload_checkpoint: loaded [0-9a-f]{16}$",
                                     text, re.M)) == ["/vehicle_1", "/vehicle_2", "/vehicle_3"]
        after = _run(system, ["ros2", "param", "get", "/vehicle_2/agent", "checkpoint"])
        assert after.stdout.strip().endswith("data/default.pt"), after.stdout
        echo = by_command["ros2 topic echo /sim/step_info --once"].stdout
        assert "tick:" in echo and echo.endswith("---\n"), echo
        assert "success=True" in next(o.stdout for c, o in by_command.items()
                                      if "reset_episode" in c)
        assert "average rate:" in by_command["ros2 topic hz /sim/step_info"].stdout
        info = next(o.stdout for c, o in by_command.items() if c.startswith("ros2 bag info"))
        assert "/sim/step_info" in info, info

        sim = procs["sim"]
        system.stop(sim)
        for n, proc in procs.items():
            if n != "sim":
                system.stop(proc)
        assert "not acknowledged" not in sim.log(), sim.log()[-3000:]
        for n, proc in procs.items():
            assert "argv[0]=" not in proc.log(), f"{n} printed pybullet's argv[0]= line"
        # vehicle 1 alone was set to default.pt between the two reload_all: its neighbours ran
        # the clone for a while, every tick; told once per neighbour, then counted. (A
        # reload_all reaches the agents one after another, so a neighbour may also see the
        # other pair of checkpoints for a tick or two: another kind, told once on its own.)
        clone_id, default_id = (re.search(r"loaded ([0-9a-f]{16})$", text, re.M).group(1)
                                for text in reloads)
        for k in (2, 3):
            told = re.findall(rf"rejected features of vehicle 1: checkpoint '{default_id}' is "
                              rf"not this agent's '{clone_id}'; .*agents share features only",
                              procs[f"agent{k}"].log())
            assert len(told) == 1, procs[f"agent{k}"].log()[-3000:]
    finally:
        problems = system.shutdown()
    assert not problems, problems


#: the README commands that only read the graph (a run of them is started at once: nothing one
#: of them does changes what another sees)
READING = {("node", "list"), ("topic", "list"), ("topic", "info"), ("topic", "echo"),
           ("topic", "hz"), ("service", "list"), ("param", "get"), ("param", "list")}


def _reading_groups(commands: list[str]) -> list[list[str]]:
    """The commands in order, consecutive reading ones (:data:`READING`) grouped together, every
    other command alone."""
    groups: list[list[str]] = []
    after_reading = False
    for command in commands:
        reads = tuple(shlex.split(command)[1:3]) in READING
        if reads and after_reading:
            groups[-1].append(command)
        else:
            groups.append([command])
        after_reading = reads
    return groups


def _run_all(system: RosSystem, commands: list[list[str]],
             ticks: Callable[[], list] | None = None) -> list[subprocess.CompletedProcess[str]]:
    """:func:`_run` of each command, all at once; their outputs in order."""
    if len(commands) == 1:
        return [_run(system, commands[0], ticks)]
    results: list[subprocess.CompletedProcess[str] | None] = [None] * len(commands)

    def one(i: int) -> None:
        results[i] = _run(system, commands[i], ticks)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(len(commands))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert all(r is not None for r in results)
    return [r for r in results if r is not None]


def _run(system: RosSystem, words: list[str], ticks: Callable[[], list] | None = None,
         timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    """One README command in the graph's environment. A Ctrl-C one gets its SIGINT once its
    output shows :data:`INTERRUPT_WHEN`'s text (a recorder also waits for three ticks published
    after it was ready, so its bag holds messages); ``timeout_s`` is only the last guard."""
    proc = subprocess.Popen(words, env=system.env, cwd=system.workdir, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out: dict[str, list[str]] = {"stdout": [], "stderr": []}
    readers = [threading.Thread(target=_read_lines, args=(pipe, out[name]), daemon=True)
               for name, pipe in (("stdout", proc.stdout), ("stderr", proc.stderr))]
    for reader in readers:
        reader.start()
    deadline = time.monotonic() + timeout_s
    signal_when = INTERRUPT_WHEN.get(tuple(words[1:3]))
    timed_out = False
    if signal_when is not None:
        while not any(signal_when in line for line in out["stdout"] + out["stderr"]):
            if proc.poll() is not None or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        if words[1] == "bag" and ticks is not None:
            seen = len(ticks())
            while len(ticks()) < seen + 3 and time.monotonic() < deadline:
                time.sleep(0.05)
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        timed_out = True
    for reader in readers:
        reader.join(timeout=10.0)
    stdout, stderr = "".join(out["stdout"]), "".join(out["stderr"])
    if timed_out:
        return subprocess.CompletedProcess(words, -9, stdout, stderr + "\n(timed out)")
    return subprocess.CompletedProcess(words, proc.returncode, stdout, stderr)


def _read_lines(pipe: Any, into: list[str]) -> None:
    for line in pipe:
        into.append(line)
    pipe.close()
