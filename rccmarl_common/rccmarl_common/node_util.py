"""Declare ROS parameters from a frozen config dataclass, and run a node with clean shutdown.

Every node of rccmarl has one frozen dataclass config (fields with units, validated in
``__post_init__``). :func:`declare_config` declares one ROS parameter per field, with the
field's default and type, reads the values given with ``--ros-args -p name:=value`` and builds
the config, so a bad value stops the node at start with the config's own message.
:func:`bad_parameter` turns the errors of what the node then builds from its config (a
checkpoint, a key file, the world) into the same stop. :func:`run` wraps a node's main: Ctrl-C
and SIGTERM shut it down with exit status 0, a bad parameter exits with status 2 and a
one-line reason.

Errors are mapped once, here, for every ``ros2 run`` executable: bad ROS arguments (an rcl
parse error), a :class:`ParameterError` and any exception type the node names as a *user*
error (``user_errors``: a missing file, a damaged bag) end the process with one line on stderr
and exit status 2; anything else is a bug and keeps its traceback (status 1). A config's
validation error is a bad parameter only when it is of the types the config raises for bad
values (``declare_config(..., errors=...)``, ValueError by default): an unexpected exception
while building a config is a bug, not "bad parameter".
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import os
import re
import signal
import sys
import tempfile
import threading
import traceback
import typing
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any, TypeVar

C = TypeVar("C")


class ParameterError(Exception):
    """A ROS parameter given to a node is missing, of the wrong type, or invalid."""


_TYPE_WORDS = {"INTEGER": "an integer", "DOUBLE": "a number", "STRING": "a string",
               "BOOL": "a bool", "INTEGER_ARRAY": "a list of integers",
               "DOUBLE_ARRAY": "a list of numbers", "STRING_ARRAY": "a list of strings",
               "BOOL_ARRAY": "a list of bools", "BYTE_ARRAY": "a list of bytes"}


def _override_message(name: str, exc: Exception) -> str:
    """rclpy's text for a mistyped ``-p name:=value`` as one plain sentence."""
    text = " ".join(str(exc).split())
    match = re.search(r"to '(.*)' of type '(\w+)', expecting type '(\w+)'", text)
    if match:
        value, _got, want = match.groups()
        return (f"parameter '{name}' must be {_TYPE_WORDS.get(want, want.lower())}, "
                f"got {value!r}")
    return f"parameter '{name}': {text}"


def _coerce(name: str, value: Any, kind: Any) -> Any:
    origin = typing.get_origin(kind)
    if kind is bool:
        if not isinstance(value, bool):
            raise ParameterError(f"parameter '{name}' must be a bool, got {value!r}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParameterError(f"parameter '{name}' must be an integer, got {value!r}")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParameterError(f"parameter '{name}' must be a number, got {value!r}")
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise ParameterError(f"parameter '{name}' must be a string, got {value!r}")
        return value
    if origin is tuple:
        (item,) = {a for a in typing.get_args(kind) if a is not Ellipsis}
        if not isinstance(value, (list, tuple)):
            raise ParameterError(f"parameter '{name}' must be a list, got {value!r}")
        return tuple(_coerce(name, v, item) for v in value)
    raise ParameterError(f"parameter '{name}' has an unsupported type {kind}")


def declare_config(node: Any, cls: type[C], *, exclude: tuple[str, ...] = (),
                   errors: tuple[type[Exception], ...] = (ValueError,)) -> C:
    """Declare one parameter per field of ``cls`` on ``node``; return the validated config.

    List fields (``tuple[int, ...]`` etc.) with an empty default are declared with their
    element type so ``-p targets:=[2]`` is accepted; a list of strings also takes one string
    (``-p topics:=/sim/step_info`` is ``["/sim/step_info"]``). Raises :class:`ParameterError`
    (with the config's own message) when the config rejects a value with one of ``errors``
    (the types its validation raises: the package's config error); any other exception
    propagates as the bug it is.
    """
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.exceptions import (
        InvalidParameterException,
        InvalidParameterTypeException,
        InvalidParameterValueException,
        ParameterUninitializedException,
    )
    from rclpy.parameter import Parameter

    # what rclpy raises for a value given with `-p` that does not fit the declaration
    bad_override = (InvalidParameterException, InvalidParameterTypeException,
                    InvalidParameterValueException, ParameterUninitializedException,
                    TypeError, ValueError)

    hints = typing.get_type_hints(cls)
    values: dict[str, Any] = {}
    array_types = {int: Parameter.Type.INTEGER_ARRAY, float: Parameter.Type.DOUBLE_ARRAY,
                   str: Parameter.Type.STRING_ARRAY, bool: Parameter.Type.BOOL_ARRAY}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name in exclude or not f.init:
            continue
        kind = hints[f.name]
        default: Any = f.default
        if default is dataclasses.MISSING and f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()  # type: ignore[misc,operator]
        try:
            if typing.get_origin(kind) is tuple and str in typing.get_args(kind):
                # dynamic typing: a single string is a list of one (-p remap:=/a:=/b)
                raw = node.declare_parameter(f.name, list(default) or None,
                                             ParameterDescriptor(dynamic_typing=True)).value
                raw = [] if raw is None else [raw] if isinstance(raw, str) else raw
            elif typing.get_origin(kind) is tuple:
                (item,) = {a for a in typing.get_args(kind) if a is not Ellipsis}
                param = node.declare_parameter(
                    f.name, Parameter.Type.from_parameter_value(list(default))
                    if default else array_types[item])
                raw = param.value if param.value is not None else []
                if param.type_ == Parameter.Type.NOT_SET:
                    raw = list(default)
            elif kind is float:
                # dynamic typing: `-p eps:=1` (an integer literal) is fine for a float field;
                # _coerce below still rejects non-numbers with the field's name
                raw = node.declare_parameter(
                    f.name, default, ParameterDescriptor(dynamic_typing=True)).value
            else:
                raw = node.declare_parameter(f.name, default).value
        except bad_override as exc:
            raise ParameterError(_override_message(f.name, exc)) from exc
        values[f.name] = _coerce(f.name, raw, kind)
    try:
        return cls(**values)
    except errors as exc:
        raise ParameterError(str(exc)) from exc


@contextlib.contextmanager
def bad_parameter(*errors: type[Exception], prefix: str = "") -> Iterator[None]:
    """Within the block, an exception of ``errors`` is a bad parameter: it is raised again as a
    :class:`ParameterError` with its message after ``prefix``, so :func:`run` ends the node with
    that one line and status 2.

    For what a node builds from its config once :func:`declare_config` has it (a checkpoint
    loaded, a key file read, the world built), where the builder's own error names the
    parameter's bad value; an exception of any other type propagates unchanged::

        self.config = declare_config(self, AgentConfig, errors=(AgentError,))
        with bad_parameter(CheckpointError, prefix="checkpoint: "):
            self.runner = PolicyRunner(self.config)
    """
    try:
        yield
    except errors as exc:
        raise ParameterError(f"{prefix}{exc}") from exc


def message_class(type_name: str) -> Any:
    """``"pkg/msg/Name"`` -> the generated rclpy message class; ImportError, AttributeError or
    ValueError when there is none."""
    pkg, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


class Throttle:
    """Lets a log line of each kind through at most once per ``period_s`` (kinds are the text
    with its numbers blanked), so a flood of malformed input cannot flood the log while every
    kind of rejection is still logged at least once."""

    def __init__(self, period_s: float = 1.0) -> None:
        self.period_s = period_s
        self._last: dict[str, float] = {}
        self.suppressed = 0

    def allow(self, text: str, now_s: float) -> bool:
        """True when ``text`` may be logged now."""
        kind = re.sub(r"[-+]?\d[\d.e+-]*|nan|inf", "#", text)
        last = self._last.get(kind)
        if last is not None and now_s - last < self.period_s:
            self.suppressed += 1
            return False
        if len(self._last) > 256:
            self._last.clear()
        self._last[kind] = now_s
        return True


class Deadline:
    """A one-shot timer of a node: ``arm(at_s)`` calls ``callback`` once at that monotonic
    time, unless ``disarm()``ed or armed again first. Waiting for something with a time limit
    is then event-driven: the node sleeps until a message or the limit, instead of a periodic
    timer that trades idle CPU for how late the limit is noticed."""

    def __init__(self, node: Any, callback: Callable[[], None]) -> None:
        self._callback = callback
        self.at_s: float | None = None
        from rclpy.clock import Clock, ClockType

        # The steady clock: a time limit counts wall time whether or not the node follows a
        # simulated /clock (use_sim_time), and it is created cancelled.
        self._timer = node.create_timer(3600.0, self._fire, autostart=False,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))

    def arm(self, at_s: float) -> None:
        """Fire at monotonic time ``at_s`` (at once if it has passed); replaces any earlier."""
        import time

        self.at_s = at_s
        self._timer.timer_period_ns = max(1, int((at_s - time.monotonic()) * 1e9))
        self._timer.reset()

    def disarm(self) -> None:
        """Do not fire."""
        self.at_s = None
        self._timer.cancel()

    def _fire(self) -> None:
        self._timer.cancel()
        if self.at_s is not None:
            self.at_s = None
            self._callback()


def format_param(value: Any) -> str:
    """A Python value as the text of ``-p name:=value`` (rcl reads it as YAML)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(format_param(v) for v in value) + "]"
    if isinstance(value, float):
        text = repr(value)
        return f"{value:.9f}".rstrip("0") if "e" in text else text
    if isinstance(value, str):
        # quote strings that YAML would otherwise read as numbers/bools/empty
        if value == "" or re.fullmatch(r"[-+]?[0-9.eE]+|true|false|null|~", value):
            return f"'{value}'"
        return value
    return str(value)


def ros2_run_command(package: str, executable: str, *,
                     params: Mapping[str, Any] | None = None,
                     remaps: Mapping[str, str] | None = None,
                     namespace: str | None = None, args: Sequence[str] = ()) -> list[str]:
    """The ``ros2 run package executable [args] --ros-args -p ... -r ...`` command line a user
    would type (used by the test harness and the scripted experiments)."""
    cmd = ["ros2", "run", package, executable, *args]
    ros_args: list[str] = []
    for key, value in (params or {}).items():
        ros_args += ["-p", f"{key}:={format_param(value)}"]
    for src, dst in (remaps or {}).items():
        ros_args += ["-r", f"{src}:={dst}"]
    if namespace:
        ros_args += ["-r", f"__ns:={namespace}"]
    return cmd + (["--ros-args", *ros_args] if ros_args else [])


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def one_line(exc: BaseException) -> str:
    """An exception's message on one line, without rcl's source locations."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return re.sub(r",? at /\S+:\d+", "", text)


@contextlib.contextmanager
def _stderr_captured() -> Any:
    """Collect what C code writes to fd 2 meanwhile; yields a function returning it."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        captured: list[bytes] = []
        try:
            yield lambda: b"".join(captured)
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            captured.append(tmp.read())


def init_ros(args: list[str] | None) -> None:
    """``rclpy.init`` with own signal handling; a bad ``--ros-args`` becomes a
    :class:`ParameterError` with rcl's reason (its own log lines are not repeated)."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    failed: Exception | None = None
    with _stderr_captured() as text:
        try:
            rclpy.init(args=args if args is not None else sys.argv,
                       signal_handler_options=SignalHandlerOptions.NO)
        except Exception as exc:  # noqa: BLE001 - rcl's parse errors come as RCLError
            failed = exc
    if failed is not None:
        reason = one_line(failed).removeprefix("failed to initialize rcl: ")
        raise ParameterError(f"bad ROS arguments: {reason}") from None
    if text():
        sys.stderr.buffer.write(text())  # init went fine: pass rcl's notes on
        sys.stderr.flush()


def _fatal(text: str) -> None:
    print(f"[FATAL] {text}", file=sys.stderr, flush=True)


#: each node's own executor (:func:`spin_once`), kept for the node's life
_EXECUTORS: dict[int, Any] = {}


def spin_once(node: Any, timeout_sec: float) -> None:
    """Handle one ready callback of ``node``, or wait up to ``timeout_sec`` for one.

    ``rclpy.spin_once(node)`` adds the node to the global executor and removes it again on
    every call: each call wakes the wait once for the add, builds a new wait set and a new
    timeout timer, and the callbacks that one wait found ready are not handed out one after
    another. Here the node gets one ``SingleThreadedExecutor`` for its life
    (:func:`release_executor` at its end), so messages arriving together are handled from one
    wait, and an idle node sleeps in the middleware until traffic or the timeout.
    """
    executor = _EXECUTORS.get(id(node))
    if executor is None:
        from rclpy.executors import SingleThreadedExecutor

        executor = SingleThreadedExecutor(context=node.context)
        executor.add_node(node)
        _EXECUTORS[id(node)] = executor
    executor.spin_once(timeout_sec=timeout_sec)


def release_executor(node: Any) -> None:
    """Shut down the executor :func:`spin_once` made for ``node`` (no-op without one)."""
    executor = _EXECUTORS.pop(id(node), None)
    if executor is not None:
        executor.remove_node(node)
        executor.shutdown(timeout_sec=0)


def drain(spin_once: Callable[[], None], progress: Callable[[], int], limit_s: float,
          quiet_s: float = 0.3, clock: Callable[[], float] | None = None) -> int:
    """After a stop request: go on handling what the node's readers already hold.

    Calls ``spin_once()`` until ``progress()`` (a count of handled messages) stayed the same
    for ``quiet_s``, or ``limit_s`` has passed since the start (0: not at all); returns how
    much ``progress()`` grew. A recorder behind a flood writes its backlog this way, and the
    attacker relays the frames queued before the signal instead of losing them.
    """
    import time

    now_fn = clock or time.monotonic
    before = last = progress()
    start = now_fn()
    quiet_since = start
    while now_fn() - start < limit_s:
        spin_once()
        n, now = progress(), now_fn()
        if n != last:
            last, quiet_since = n, now
        elif now - quiet_since >= quiet_s:
            break
    return last - before


#: How long :func:`run` waits in all, after ``close()``, for readers to acknowledge the node's
#: last messages before the node and its writers are destroyed. A Fast DDS reader acknowledges
#: small samples (a state, a control) only when the writer's periodic heartbeat asks for it:
#: every 0.1 s with the nodes' profile (:mod:`rccmarl_common.fastdds`), every 3 s by default,
#: which a user's own profile may keep (then the sim's last states took 2.0 s at a normal stop).
#: Waiting ends as soon as all have acked.
FLUSH_BUDGET_S = 3.5


def flush_publishers(publishers: Iterable[Any], budget_s: float,
                     clock: Callable[[], float] | None = None) -> list[str]:
    """Wait until every reliable reader has acknowledged what ``publishers`` sent.

    A writer destroyed with samples still unacknowledged loses them for every reader that had
    not got them yet (a node's last state, control or relayed frame). Each publisher's
    ``wait_for_all_acked`` gets what is left of ``budget_s`` (one total deadline, so a dead
    reader cannot hold a stop for long; once it has passed, the rest are only checked);
    returns the topics not acknowledged in time.
    """
    import time

    from rclpy.duration import Duration

    now_fn = clock or time.monotonic
    deadline = now_fn() + budget_s
    late = []
    for pub in publishers:
        left = max(0.0, deadline - now_fn())  # past the deadline: a check that does not wait
        if not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
            late.append(str(pub.topic_name))
    return late


def _flush_at_stop(node: Any) -> None:
    """:func:`flush_publishers` of a node that is stopping; a warning names what may be lost."""
    try:
        late = flush_publishers(list(node.publishers), FLUSH_BUDGET_S)
    except Exception:  # the context is gone (an external shutdown): nothing left to wait for
        return
    if late:
        node.get_logger().warning(
            f"stopping with messages not acknowledged by every reader within "
            f"{FLUSH_BUDGET_S:g} s on {', '.join(sorted(set(late)))}")


def entry_point(make_node: Callable[[], Any], **run_kwargs: Any
                ) -> Callable[[list[str] | None], int]:
    """The ``main(args)`` of a node executable: :func:`run` of ``make_node`` with
    ``run_kwargs`` (``spin``, ``soft_stop``, ...)."""
    def main(args: list[str] | None = None) -> int:
        return run(make_node, args=args, **run_kwargs)
    return main


def run(make_node: Callable[[], Any], *,
        spin: Callable[[Any, threading.Event], int | None] | None = None,
        args: list[str] | None = None,
        user_errors: tuple[type[BaseException], ...] = (),
        soft_stop: bool = False) -> int:
    """Init rclpy, build the node, spin until Ctrl-C / SIGTERM; return the exit status.

    The process runs with the project's Fast DDS profile (:mod:`rccmarl_common.fastdds`,
    unless the environment names one). ``spin``, ``soft_stop``, ``user_errors``: see
    :func:`_run`. With ``RCCMARL_PROFILE_DIR`` set, the whole run is profiled (``cProfile``)
    into ``<dir>/<executable>-<pid>.prof`` (docs/performance.md: where a node's time goes).
    """
    from rccmarl_common import fastdds

    profile = fastdds.use_profile()
    prof_dir = os.environ.get("RCCMARL_PROFILE_DIR")
    profiler = None
    if prof_dir:
        import cProfile

        profiler = cProfile.Profile()
        profiler.enable()
    try:
        return _run(make_node, spin=spin, args=args, user_errors=user_errors,
                    soft_stop=soft_stop)
    finally:
        fastdds.release(profile)
        if profiler is not None and prof_dir:
            profiler.disable()
            name = os.path.basename(sys.argv[0]) or "node"
            os.makedirs(prof_dir, exist_ok=True)
            profiler.dump_stats(os.path.join(prof_dir, f"{name}-{os.getpid()}.prof"))


def _run(make_node: Callable[[], Any], *,
         spin: Callable[[Any, threading.Event], int | None] | None,
         args: list[str] | None,
         user_errors: tuple[type[BaseException], ...],
         soft_stop: bool) -> int:
    """Init rclpy, build the node, spin until Ctrl-C / SIGTERM; return the exit status.

    ``spin(node, stop)`` replaces the default loop and may return an exit status. With
    ``soft_stop`` a signal only sets ``stop`` (the spin function ends at its next check: a
    recorder never has a write cut in half), and the default loop then calls the node's
    ``drain()`` (if any; see :func:`drain`); otherwise it raises KeyboardInterrupt in the
    spinning thread. ``user_errors`` raised while building or spinning become one line and
    status 2 (``RCCMARL_TRACEBACK=1`` shows the traceback), as bad parameters do; any other
    exception is a bug: its traceback, a line saying so, and status 1. The node's ``close()``
    (if any) runs in every case; then, while the context is up, its publishers are flushed
    (:func:`flush_publishers`, :data:`FLUSH_BUDGET_S` in all) before the node is destroyed.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException

    stop = threading.Event()
    try:
        init_ros(args)
    except ParameterError as exc:
        _fatal(str(exc))
        return 2
    # Ctrl-C and SIGTERM raise KeyboardInterrupt in the spinning thread (rather than rclpy's
    # handler shutting the context down under us), so the node can still log its last words.
    def interrupt(signum: int, frame: Any) -> None:
        stop.set()  # remembered: the KeyboardInterrupt may surface as another exception
        _raise_interrupt(signum, frame)

    handler: Any = (lambda signum, frame: stop.set()) if soft_stop else interrupt
    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    node = None
    status = 0
    try:
        node = make_node()
        if spin is not None:
            status = spin(node, stop) or 0
        else:
            # short waits: a Python signal handler only runs between them (rclpy.spin blocks
            # in C until the next callback, so Ctrl-C would wait for traffic)
            while rclpy.ok() and not stop.is_set():
                spin_once(node, 0.1)
            # a soft-stopped node with a drain() handles what its readers already hold
            node_drain = getattr(node, "drain", None)
            if soft_stop and callable(node_drain) and rclpy.ok():
                node_drain()
    except ParameterError as exc:
        _fatal(f"bad parameter: {one_line(exc)}")
        status = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except user_errors as exc:
        if os.environ.get("RCCMARL_TRACEBACK"):
            raise
        _fatal(one_line(exc))
        status = 2
    except Exception as exc:  # noqa: BLE001 - the one place a bug is reported as one
        if not (stop.is_set() and not soft_stop):
            # (else the signal's KeyboardInterrupt was raised inside rclpy's C++ code, taking
            # a message under a flood, and pybind11 reported it as a RuntimeError "Unable to
            # convert call argument": a requested stop, not a bug)
            traceback.print_exc()
            _fatal(f"internal error ({type(exc).__name__}): this is a bug, not a bad input; "
                   "please report it with the traceback above")
            status = 1
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if callable(close):
                close()
            if rclpy.ok():
                _flush_at_stop(node)
            try:
                release_executor(node)
                node.destroy_node()
            except Exception:  # already destroyed with the context
                pass
        rclpy.try_shutdown()
    return status
