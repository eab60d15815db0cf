"""Every shell command in README.md's code blocks is checked against the code it names.

``python -m trainer.X ...`` must parse with that module's real argument parser (stopped right
after parsing, so nothing runs); ``ros2 run PKG EXE --ros-args -p name:=value`` must name a
console script of PKG and parameters its node declares; ``ros2 VERB ...`` must parse with the
stand-in's parser. Any other command must be one this test knows is exercised elsewhere, so a
new kind of command in the README fails here until it is checked.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import importlib.machinery
import importlib.util
import re
import shlex
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

#: node executable -> its config dataclass (the ROS parameters it declares)
NODE_CONFIGS = {
    ("sim_node", "sim"): "sim_node.gate:SimNodeConfig",
    ("sim_node", "driver"): "sim_node.driver:DriverConfig",
    ("agent_node", "agent"): "agent_node.runner:AgentConfig",
    ("attacker_node", "attacker"): "attacker_node.runner:AttackerConfig",
    ("trainer", "record"): "trainer.record:RecorderConfig",
    ("trainer", "replay"): "trainer.replay:ReplayConfig",
}
#: ros2 run params that every node accepts
COMMON_PARAMS = {"use_sim_time"}


def readme_commands() -> list[list[str]]:
    """Each command of README.md's ```bash blocks as tokens (``a && b`` gives two)."""
    text = (REPO / "README.md").read_text()
    commands: list[list[str]] = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.DOTALL):
        for line in block.replace("\\\n", " ").splitlines():  # join `\` continuations
            tokens = shlex.split(line, comments=True)
            while tokens:
                if "&&" in tokens:
                    cut = tokens.index("&&")
                    commands.append(tokens[:cut])
                    tokens = tokens[cut + 1:]
                else:
                    commands.append(tokens)
                    tokens = []
    return commands


COMMANDS = readme_commands()


class _Parsed(Exception):
    """Raised instead of returning from parse_args: the command line parsed, stop here."""


def dry_parse_main(module: str, argv: list[str], monkeypatch: pytest.MonkeyPatch) -> None:
    """Run ``module.main(argv)`` only up to its argument parsing (strict: unknown = error)."""
    original = argparse.ArgumentParser.parse_args

    def parse_then_stop(self, args=None, namespace=None):
        original(self, args, namespace)
        raise _Parsed

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
    mod = importlib.import_module(module)
    if hasattr(mod, "existing_file"):  # README paths are examples: parse, do not stat them
        monkeypatch.setattr(mod, "existing_file", str)
    main = mod.main
    try:
        main(argv)
    except SystemExit as exc:
        pytest.fail(f"python -m {module} {shlex.join(argv)}: argparse rejected it (exit "
                    f"{exc.code})")
    except _Parsed:
        return
    pytest.fail(f"python -m {module} returned without parsing its arguments")


def console_scripts(package: str) -> set[str]:
    """Executables ``setup.py`` of ``package`` installs (``name = module:func``)."""
    return set(re.findall(r'"(\w+) = [\w.]+:\w+"', (REPO / package / "setup.py").read_text()))


def check_ros2_run(tokens: list[str]) -> None:
    package, executable, *rest = tokens[2:]
    assert executable in console_scripts(package), f"{package} has no executable {executable}"
    if "--ros-args" not in rest:
        return
    ros_args = rest[rest.index("--ros-args") + 1:]
    params = [ros_args[i + 1].split(":=")[0] for i, t in enumerate(ros_args) if t == "-p"]
    module, cls = NODE_CONFIGS[(package, executable)].split(":")
    fields = {f.name for f in dataclasses.fields(getattr(importlib.import_module(module), cls))}
    unknown = set(params) - fields - COMMON_PARAMS
    assert not unknown, f"ros2 run {package} {executable}: no parameter(s) {sorted(unknown)}"
    for i, t in enumerate(ros_args):
        if t in ("-p", "-r"):
            assert ":=" in ros_args[i + 1], f"{t} {ros_args[i + 1]} needs name:=value"


def stand_in_parser() -> argparse.ArgumentParser:
    loader = importlib.machinery.SourceFileLoader("ros2_stand_in", str(REPO / "ros_ws/bin/ros2"))
    spec = importlib.util.spec_from_loader("ros2_stand_in", loader)
    assert spec is not None
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module.build_parser()


def check_other(tokens: list[str]) -> None:
    """Commands exercised by other tests: check what they name exists."""
    head = tokens[0]
    if head == "make":
        targets = re.findall(r"^([\w-]+):", (REPO / "Makefile").read_text(), re.MULTILINE)
        assert tokens[1] in targets, f"Makefile has no target {tokens[1]}"
    elif head in ("bash", "source"):  # setup.sh: test_setup.py; env.sh: test_ros2_cli.py
        assert (REPO / tokens[1]).is_file(), tokens
    elif head == "cd":
        assert (REPO / tokens[1]).is_dir(), tokens
    elif head == "colcon":  # test_colcon_test.py runs both verbs
        assert tokens[1] in ("test", "test-result"), tokens
    else:
        pytest.fail(f"README command not checked by any test: {shlex.join(tokens)}")


def test_readme_has_commands_of_each_kind():
    heads = {(t[0], t[1]) for t in COMMANDS if len(t) > 1}
    assert ("ros2", "run") in heads and ("python", "-m") in heads and ("ros2", "topic") in heads


@pytest.mark.parametrize("tokens", COMMANDS, ids=[shlex.join(t)[:60] for t in COMMANDS])
def test_readme_command_matches_the_code(tokens, monkeypatch):
    if tokens[:2] == ["python", "-m"]:
        dry_parse_main(tokens[2], tokens[3:], monkeypatch)
    elif tokens[0] == "torchrun":  # torchrun [its options] -m MODULE ARGS (test_distributed)
        module_at = tokens.index("-m")
        dry_parse_main(tokens[module_at + 1], tokens[module_at + 2:], monkeypatch)
    elif tokens[:2] == ["ros2", "run"]:
        check_ros2_run(tokens)
    elif tokens[0] == "ros2":
        try:
            stand_in_parser().parse_args(tokens[1:])
        except SystemExit as exc:
            pytest.fail(f"{shlex.join(tokens)}: the ros2 stand-in rejects it (exit {exc.code})")
    else:
        check_other(tokens)
