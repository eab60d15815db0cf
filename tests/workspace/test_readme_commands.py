"""Every command shown in README.md and docs/*.md is checked against the code it names.

Sources: each fenced ```bash block; each unlabelled fenced block that starts with a command
(a usage synopsis, as docs/bags.md's); each inline code span that starts with one. Usage
notation is read as a reader would: ``[...]`` is optional (kept, first alternative of
``a|b``), ``...`` elides options shown elsewhere (required options may then be missing), and
the placeholders of :data:`PLACEHOLDERS` stand for what the reader fills in.

``python -m MOD ...`` must parse with that module's real argument parser (stopped right after
parsing, so nothing runs; paths are examples, not stat'ed); ``torchrun ... -m MOD ...`` must
parse with torchrun's own parser and MOD's; ``ros2 run PKG EXE`` must name a console script
of PKG, ``--ros-args`` only parameters its node declares (and well-formed ``-p``/``-r``), and
arguments of a non-node executable must parse with its parser; ``ros2 VERB ...`` must parse
with the stand-in's parser (``ros2 security`` is SROS2's, on a real install: its verbs and
arity are checked). Any other command must be one this test knows is exercised elsewhere, so
a new kind of command in the docs fails here until it is checked.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import importlib.machinery
import importlib.util
import inspect
import re
import shlex
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]

#: node executable -> its config dataclass (the ROS parameters it declares)
NODE_CONFIGS = {
    ("sim_node", "sim"): "sim_node.gate:SimNodeConfig",
    ("sim_node", "driver"): "sim_node.driver:DriverConfig",
    ("agent_node", "agent"): "agent_node.runner:AgentConfig",
    ("attacker_node", "attacker"): "attacker_node.runner:AttackerConfig",
    ("attacker_node", "tamper"): "attacker_node.tamper:TamperConfig",
    ("trainer", "record"): "trainer.nodes.record:RecorderConfig",
    ("trainer", "replay"): "trainer.nodes.replay:ReplayConfig",
}
#: ros2 run params that every node accepts
COMMON_PARAMS = {"use_sim_time"}
#: --ros-args flags (rcl's) that take one value, besides -p and -r
ROS_ARGS_FLAGS = {"--enclave", "-e", "--params-file", "--log-level"}
#: usage placeholders -> a value every option that takes them parses (int, float or path)
PLACEHOLDERS = {"N": "1", "E": "0", "R": "1.0", "P": "x.pt", "K": "1", "PATH": "x.pt",
                "BAG": "bags/x", "NEW_BAG": "bags/y", "SRC": "bags/x", "DST": "bags/y",
                "GLOB...": "/x/*"}
#: SROS2's verbs (ros2 security, real install only: docs/security.md) -> positional arguments
SROS2_VERBS = {"create_keystore": 1, "create_enclave": 2, "create_permission": 3,
               "list_enclaves": 1, "generate_artifacts": None, "generate_policy": None}
COMMAND_HEADS = ("python ", "ros2 ", "torchrun ", "make ", "bash ", "source ", "colcon ",
                 "cd ")


def _normalise(line: str) -> str:
    """One shell line in usage notation -> a plain one (see the module docstring).

    Outside quotes: a ``#`` that starts a word ends the line; ``[`` that starts a word opens
    an optional group (dropped, the group kept) and its ``]`` closes it; inside a group
    ``|`` starts the other alternatives, which are dropped; ``;`` becomes its own word.
    """
    out: list[str] = []
    quote = ""
    groups: list[int] = []  # per open optional group: its inner bracket depth
    skipping = 0  # > 0: inside a dropped alternative, the group depth to skip to
    for i, ch in enumerate(line):
        at_word_start = i == 0 or line[i - 1].isspace()
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and at_word_start:
            break
        elif ch == "[" and at_word_start:
            groups.append(0)
            continue
        elif ch == "[" and groups:
            groups[-1] += 1
        elif ch == "]" and groups and groups[-1] == 0:
            if skipping == len(groups):
                skipping = 0
            groups.pop()
            continue
        elif ch == "]" and groups:
            groups[-1] -= 1
        elif ch == "|" and groups and groups[-1] == 0 and not skipping:
            skipping = len(groups)
            continue
        elif ch == ";":
            ch = " ; "
        if not skipping:
            out.append(ch)
    return "".join(out)


def _split_commands(tokens: list[str]) -> list[list[str]]:
    """Tokens of one line -> commands (``&&``, ``;`` separate; ``for`` / ``do`` / ``done``)."""
    commands: list[list[str]] = [[]]
    for tok in tokens:
        if tok in ("&&", ";", "|"):
            commands.append([])
        elif tok == "do" and not commands[-1]:
            continue  # `do CMD`: the loop's body is an ordinary command
        else:
            commands[-1].append(tok)
    out = []
    for cmd in commands:
        cmd = [PLACEHOLDERS.get(t, t) for t in cmd]
        while cmd and re.fullmatch(r"[A-Z_][A-Z0-9_]*=\S*", cmd[0]) and len(cmd) > 1:
            cmd = cmd[1:]  # NAME=value CMD: the environment of one command
        if cmd and cmd != ["done"]:
            out.append(cmd)
    return out


def _commands(text: str, where: str) -> list[tuple[str, list[str]]]:
    """Commands of shell text (``\\`` continuations joined), each with where it is from."""
    found = []
    for line in text.replace("\\\n", " ").splitlines():
        for cmd in _split_commands(shlex.split(_normalise(line))):
            found.append((where, cmd))
    return found


def doc_commands() -> list[tuple[str, list[str]]]:
    """Each command of the docs' shell blocks (```bash, or unlabelled that start with one)."""
    found = []
    for doc in DOCS:
        text = doc.read_text()
        for lang, block in re.findall(r"^```(\w*)\n(.*?)^```", text, re.DOTALL | re.MULTILINE):
            if lang == "bash" or (lang == "" and block.lstrip().startswith(COMMAND_HEADS)):
                found += _commands(block, doc.name)
    return found


def inline_commands() -> list[tuple[str, list[str]]]:
    """Inline code spans of the docs that are a whole command (not a bare ``ros2 run``)."""
    found = []
    for doc in DOCS:
        prose = re.sub(r"^```.*?^```", "", doc.read_text(), flags=re.DOTALL | re.MULTILINE)
        for span in re.findall(r"`([^`\n]+)`", prose):
            words = span.split()
            # a bare `ros2 run` or `ros2 security` names a tool, not a command
            least = {"run": 4}.get(words[1], 3) if words[:1] == ["ros2"] and words[1:] else 2
            if span.startswith(COMMAND_HEADS) and len(words) >= least:
                found += _commands(span, doc.name + " (inline)")
    return found


COMMANDS = doc_commands()
INLINE = inline_commands()


def _ids(commands: list[tuple[str, list[str]]]) -> list[str]:
    return [f"{where}: {shlex.join(t)[:60]}" for where, t in commands]


class _Parsed(Exception):
    """Raised instead of returning from parse_args: the command line parsed, stop here."""


def dry_parse(main: Callable[..., Any], argv: list[str], what: str,
              monkeypatch: pytest.MonkeyPatch, elided: bool = False) -> argparse.Namespace:
    """Run ``main(argv)`` (or ``main()`` with ``sys.argv``) only up to its argument parsing.

    Strict (unknown options are errors); ``elided`` (the doc wrote ``...``) lets required
    options be missing.
    """
    original = argparse.ArgumentParser.parse_args
    parsed: list[argparse.Namespace] = []

    def parse_then_stop(self, args=None, namespace=None):
        if elided:
            for action in self._actions:
                action.required = False
        parsed.append(original(self, args, namespace))
        raise _Parsed

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
    monkeypatch.setattr(sys, "argv", [what, *argv])
    try:
        main(argv) if inspect.signature(main).parameters else main()
    except SystemExit as exc:
        pytest.fail(f"{what} {shlex.join(argv)}: argparse rejected it (exit {exc.code})")
    except _Parsed:
        return parsed[0]
    pytest.fail(f"{what} returned without parsing its arguments")


def module_main(module: str, monkeypatch: pytest.MonkeyPatch) -> Callable[..., Any]:
    """``module.main``; the module must exist (paths it would stat are parsed, not stat'ed)."""
    assert importlib.util.find_spec(module) is not None, f"no module {module}"
    # a command module at the top of trainer/ only re-exports the main of its subpackage module
    mod = sys.modules[importlib.import_module(module).main.__module__]
    if hasattr(mod, "existing_file"):  # doc paths are examples: parse, do not stat them
        monkeypatch.setattr(mod, "existing_file", str)
    return mod.main


def script_main(path: str, monkeypatch: pytest.MonkeyPatch) -> Callable[..., Any]:
    """``main`` of a script run as ``python path.py`` (loaded without running it; its folder
    comes first on sys.path, as ``python path.py`` puts it)."""
    assert (REPO / path).is_file(), f"no script {path}"
    monkeypatch.syspath_prepend(str((REPO / path).parent))
    spec = importlib.util.spec_from_file_location(Path(path).stem, REPO / path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main


def check_python(tokens: list[str], monkeypatch: pytest.MonkeyPatch, inline: bool) -> None:
    elided = "..." in tokens
    tokens = [t for t in tokens if t != "..."]
    if tokens[1] == "-m" and tokens[2] == "pytest":
        for arg in tokens[3:]:
            if not arg.startswith("-"):
                assert (REPO / arg.split("::")[0]).exists(), f"pytest: no {arg}"
        return
    if tokens[1] == "-m":
        main = module_main(tokens[2], monkeypatch)
        argv = tokens[3:]
        if not argv and not elided and inline:  # prose names the module: it exists
            return
    else:
        main = script_main(tokens[1], monkeypatch)
        argv = tokens[2:]
    dry_parse(main, argv, shlex.join(tokens[:3]), monkeypatch, elided)


def check_torchrun(tokens: list[str], monkeypatch: pytest.MonkeyPatch) -> None:
    """torchrun's options parse with torchrun's parser, the module's with the module's."""
    from torch.distributed.run import get_args_parser

    elided = "..." in tokens
    tokens = [t for t in tokens if t != "..."]
    try:
        args = get_args_parser().parse_args(tokens[1:])
    except SystemExit as exc:
        pytest.fail(f"{shlex.join(tokens)}: torchrun rejects it (exit {exc.code})")
    assert args.module, "torchrun without -m: the docs run modules"
    main = module_main(args.training_script, monkeypatch)
    dry_parse(main, args.training_script_args, f"-m {args.training_script}", monkeypatch,
              elided)


def console_scripts(package: str) -> dict[str, str]:
    """Executables ``setup.py`` of ``package`` installs -> their ``module:func``."""
    text = (REPO / package / "setup.py").read_text()
    return dict(re.findall(r'"(\w+) = ([\w.]+:\w+)"', text))


def check_ros2_run(tokens: list[str], monkeypatch: pytest.MonkeyPatch) -> None:
    package, executables, *rest = tokens[2:]
    scripts = console_scripts(package)
    for executable in executables.split("|"):  # `train|collect`: prose names several
        assert executable in scripts, f"{package} has no executable {executable}"
    if "..." in rest:
        return
    ros_at = rest.index("--ros-args") if "--ros-args" in rest else len(rest)
    if rest[:ros_at]:  # arguments of a plain program (keygen, bag_repair): its parser
        module, func = scripts[executables].split(":")
        main = getattr(importlib.import_module(module), func)
        dry_parse(main, rest[:ros_at], f"ros2 run {package} {executables}", monkeypatch)
    ros_args = rest[ros_at + 1:]
    params = []
    i = 0
    while i < len(ros_args):
        flag = ros_args[i]
        assert flag in ("-p", "-r", *ROS_ARGS_FLAGS) and i + 1 < len(ros_args), (
            f"--ros-args: {flag} is not a ros argument with its value")
        if flag in ("-p", "-r"):
            assert ":=" in ros_args[i + 1], f"{flag} {ros_args[i + 1]} needs name:=value"
        if flag == "-p":
            params.append(ros_args[i + 1].split(":=")[0])
        i += 2
    if not params:
        return
    module, cls = NODE_CONFIGS[(package, executables)].split(":")
    fields = {f.name for f in dataclasses.fields(getattr(importlib.import_module(module), cls))}
    unknown = set(params) - fields - COMMON_PARAMS
    assert not unknown, f"ros2 run {package} {executables}: no parameter(s) {sorted(unknown)}"


def stand_in_parser() -> argparse.ArgumentParser:
    loader = importlib.machinery.SourceFileLoader("ros2_stand_in", str(REPO / "ros_ws/bin/ros2"))
    spec = importlib.util.spec_from_loader("ros2_stand_in", loader)
    assert spec is not None
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module.build_parser()


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def check_ros2_verb(tokens: list[str], inline: bool) -> None:
    if tokens[1] == "security":  # SROS2, on a real install only (docs/security.md)
        verb = tokens[2]
        assert verb in SROS2_VERBS, f"ros2 security has no verb {verb}"
        positional = [t for t in tokens[3:] if not t.startswith("-")]
        if not inline and SROS2_VERBS[verb] is not None:
            assert len(positional) == SROS2_VERBS[verb], f"{shlex.join(tokens)}: arity"
        return
    if inline:  # prose names verbs (`ros2 bag info`, `ros2 pkg a|b|c`): they must exist
        parser = stand_in_parser()
        for word in tokens[1:3]:
            choices = _subcommands(parser)
            if not choices:
                break
            for name in word.split("|"):
                assert name in choices, f"{shlex.join(tokens)}: the stand-in has no {name}"
            parser = choices[word.split("|")[0]]
        return
    try:
        stand_in_parser().parse_args(tokens[1:])
    except SystemExit as exc:
        pytest.fail(f"{shlex.join(tokens)}: the ros2 stand-in rejects it (exit {exc.code})")


def check_other(tokens: list[str]) -> None:
    """Commands exercised by other tests: check what they name exists."""
    head = tokens[0]
    if head == "make":
        makefile = (REPO / "Makefile").read_text()
        targets = re.findall(r"^([\w-]+):", makefile, re.MULTILINE)
        variables = set(re.findall(r"^(\w+) \?=", makefile, re.MULTILINE)) | {"PYTEST_ARGS"}
        for arg in tokens[1:]:
            if "=" in arg:
                assert arg.split("=")[0] in variables, f"Makefile has no variable {arg}"
            else:
                assert arg in targets, f"Makefile has no target {arg}"
    elif head in ("bash", "source"):  # setup.sh: test_setup.py; env.sh: test_ros2_cli.py
        assert (REPO / tokens[1]).is_file(), tokens
        if tokens[1] == "scripts/demo.sh":
            assert set(tokens[2:]) <= {"--dry-run"}, tokens  # test_demo.py
    elif head == "cd":
        assert (REPO / tokens[1]).is_dir(), tokens
    elif head == "colcon":  # test_colcon_test.py runs both verbs
        assert tokens[1] in ("test", "test-result"), tokens
    elif head == "export":  # export NAME=value ...
        assert all(re.fullmatch(r"[A-Z_][A-Z0-9_]*=\S+", t) for t in tokens[1:]), tokens
    elif head == "for":  # for NAME in WORDS (its body is checked as a command of its own)
        assert len(tokens) >= 4 and tokens[2] == "in", tokens
    else:
        pytest.fail(f"doc command not checked by any test: {shlex.join(tokens)}")


#: where the docs' checkpoints come from when the checkout does not ship them: the reader's
#: runs (trainer.learning.train --out) and shipped runs (trainer.learning.ship, models/)
MADE_BY_THE_READER = ("runs/", "models/")


def check_checkpoint_paths(tokens: list[str]) -> None:
    """A checkpoint path is shipped, or one the docs' commands make (a bare name: example)."""
    for tok in tokens:
        match = re.search(r"(?:^|[:=])([\w.-]+/[\w./-]*\.pt)$", tok)
        if match and not match.group(1).startswith(MADE_BY_THE_READER):
            assert (REPO / match.group(1)).is_file(), (
                f"{match.group(1)}: no such checkpoint in the checkout, and not one a doc "
                f"command makes (under {' or '.join(MADE_BY_THE_READER)})")


def check_command(tokens: list[str], monkeypatch: pytest.MonkeyPatch,
                  inline: bool = False) -> None:
    check_checkpoint_paths(tokens)
    if tokens[0] == "python":
        check_python(tokens, monkeypatch, inline)
    elif tokens[0] == "torchrun":
        check_torchrun(tokens, monkeypatch)
    elif tokens[:2] == ["ros2", "run"]:
        check_ros2_run(tokens, monkeypatch)
    elif tokens[0] == "ros2":
        check_ros2_verb(tokens, inline)
    else:
        check_other(tokens)


def test_docs_have_commands_of_each_kind():
    heads = {(t[0], t[1]) for _, t in COMMANDS if len(t) > 1}
    assert ("ros2", "run") in heads and ("python", "-m") in heads and ("ros2", "topic") in heads
    assert {where for where, _ in COMMANDS} >= {"README.md", "attacks.md", "bags.md",
                                                "security.md", "training.md"}
    assert any(where.endswith("(inline)") for where, _ in INLINE)


@pytest.mark.parametrize("where, tokens", COMMANDS, ids=_ids(COMMANDS))
def test_doc_command_matches_the_code(where, tokens, monkeypatch):
    check_command(tokens, monkeypatch)


@pytest.mark.parametrize("where, tokens", INLINE, ids=_ids(INLINE))
def test_inline_command_matches_the_code(where, tokens, monkeypatch):
    check_command(tokens, monkeypatch, inline=True)


def test_doc_python_imports_exist():
    """``from M import a, b`` in the docs' Python sketches names what M has."""
    for doc in DOCS:
        for block in re.findall(r"^```python\n(.*?)^```", doc.read_text(),
                                re.DOTALL | re.MULTILINE):
            for module, names in re.findall(r"^from ([\w.]+) import ([\w, ]+)", block,
                                            re.MULTILINE):
                mod = importlib.import_module(module)
                for name in names.split(","):
                    assert hasattr(mod, name.strip()), f"{doc.name}: {module} has no {name}"


def test_usage_notation_reads_as_a_reader_would():
    line = ('ros2 run trainer replay -p bag:=bags/<name> [-p topics:="[/a,/b]"] '
            '[-p mode:=timed|as_fast] [--x 1 | --y R] -p targets:=[1,2] # c [d]')
    assert shlex.split(_normalise(line)) == [
        "ros2", "run", "trainer", "replay", "-p", "bag:=bags/<name>", "-p", "topics:=[/a,/b]",
        "-p", "mode:=timed", "--x", "1", "-p", "targets:=[1,2]"]
    assert _split_commands(shlex.split(_normalise("for e in a b; do X=1 cmd $e; done"))) == [
        ["for", "e", "in", "a", "b"], ["cmd", "$e"]]


def test_live_eval_runs_the_five_conditions_by_default(monkeypatch):
    """The README: live_eval does what evaluate does (its five conditions) through ROS."""
    from trainer.live.live_eval import LiveEvalConfig
    from trainer.reporting.evaluate import PAPER_CONDITIONS as CONDITIONS

    args = dry_parse(module_main("trainer.live_eval", monkeypatch),
                     ["--checkpoint", "a.pt", "--out", "x"], "live_eval", monkeypatch)
    assert tuple(args.conditions) == tuple(CONDITIONS) and len(CONDITIONS) == 5
    shipped = str(REPO / "agent_node/agent_node/data/default.pt")
    live = LiveEvalConfig(checkpoints=(shipped,), labels=("A",), out="x")
    assert live.evaluation.conditions == tuple(CONDITIONS)


def test_every_trainer_executable_is_also_python_m_trainer_of_the_same_name() -> None:
    """``ros2 run trainer X`` and ``python -m trainer.X`` run the same function, for every
    executable; and every top-level wrapper module is one of them (issue 33 item 5)."""
    scripts = console_scripts("trainer")
    for name, target in scripts.items():
        module, func = target.split(":")
        wrapper = importlib.import_module(f"trainer.{name}")
        assert getattr(wrapper, "main") is getattr(importlib.import_module(module), func), name
    plain = {"__init__", "cli", "errors"}  # the package and its shared helpers
    wrappers = {p.stem for p in (REPO / "trainer" / "trainer").glob("*.py")} - plain
    assert wrappers == set(scripts), (
        f"wrappers without an executable: {sorted(wrappers - set(scripts))}; executables "
        f"without a wrapper: {sorted(set(scripts) - wrappers)}")
