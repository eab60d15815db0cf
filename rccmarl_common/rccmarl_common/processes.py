"""One process runner and one ROS domain policy for everything that starts rccmarl's nodes.

The test harness, ``trainer.live_eval``, ``trainer.action_deviation``, the live collector, the
benchmarks and the demo all start ``ros2 run`` processes through :class:`ProcessGroup`, on a
domain taken with :func:`claim_domain` (docs/architecture.md, "Processes and domains").

Domains. A claim is an ``flock`` on ``<lock folder>/<id>.lock`` (the folder is
``$RCCMARL_DOMAIN_LOCK_DIR``, else ``$TMPDIR/rccmarl_domains``), held until the claim is
released or its process ends (the kernel drops the lock with the process, so a crashed run
never leaves a stale claim). The file names its holder (pid and command), for the error a
second claimer gets.

* ``claim_domain(D)``: exactly domain ``D`` (a shell's shared ``ROS_DOMAIN_ID`` for the demo,
  ``--domain-id D`` of live_eval) or a one-line :class:`DomainError` naming who holds it.
* ``claim_domain()``: the first free id of the private pool 1..100 (starting at a point spread
  by pid, moving on with each claim of the process), skipping the shell's own
  ``ROS_DOMAIN_ID``, so a private run never lands where the user's terminals listen.

Processes. :class:`ProcessGroup` starts each command in a process group of its own,
with stdout and stderr in one log file per process, stdin closed, and the environment of the
group: its domain, ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (nothing leaves loopback),
unbuffered and uncoloured output, and a fresh message-auth key of the group's own (its nodes
trust each other, nobody else). Stopping sends the stop signals in turn to the whole group
(SIGINT, then SIGTERM), each with a timeout, and SIGKILL only when they failed; the processes
that had to be killed are reported. Leaving the ``with`` block stops everything still running,
also on an exception or Ctrl-C.

Readiness is read from the ROS graph, not from log text: :meth:`ProcessGroup.wait_ready`
waits until given endpoints (:func:`publisher`, :func:`subscription`, optionally of one named
node) exist on the group's domain, seen by a probe node in an rclpy context of its own. The
nodes create the endpoints that are waited on only after their checkpoint or bag is loaded.

rclpy is imported only inside the functions that need it: importing this module is cheap.
"""

from __future__ import annotations

import itertools
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from rccmarl_common.node_util import ros2_run_command

__all__ = [
    "DomainClaim", "DomainError", "Endpoint", "GraphProbe", "ManagedProcess", "PRIVATE_POOL",
    "ProcessError", "ProcessGroup", "claim_domain", "lock_dir", "node_env", "publisher",
    "subscription",
]

#: Domains of private runs (tests, evaluations, benchmarks): ROS 2's safe range on Linux.
PRIVATE_POOL = range(1, 101)
#: Every domain ROS 2 accepts (Fast DDS derives its ports from it).
VALID_DOMAINS = range(0, 233)
ENV_LOCK_DIR = "RCCMARL_DOMAIN_LOCK_DIR"

_claims = itertools.count()


class ProcessError(RuntimeError):
    """A process did not start, get ready, or stop as expected (the message says which)."""


class DomainError(ProcessError):
    """A ROS domain cannot be claimed (held by another run, or not a valid id)."""


def lock_dir() -> Path:
    """The one folder of domain locks on this machine (per TMPDIR)."""
    given = os.environ.get(ENV_LOCK_DIR)
    return Path(given) if given else Path(tempfile.gettempdir()) / "rccmarl_domains"


@dataclass
class DomainClaim:
    """A held ROS domain; a context manager that releases it on exit."""

    domain_id: int
    path: Path
    _fh: IO[str] | None = field(default=None, repr=False)

    @property
    def held(self) -> bool:
        """True until :meth:`release`."""
        return self._fh is not None

    def release(self) -> None:
        """Give the domain back (idempotent)."""
        if self._fh is not None:
            try:
                self._fh.truncate(0)
            except OSError:
                pass
            self._fh.close()  # closing the file drops the flock
            self._fh = None

    def __enter__(self) -> DomainClaim:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.release()

    def __del__(self) -> None:  # a claim dropped without release still gives the domain back
        self.release()


def _try_lock(domain: int) -> tuple[IO[str] | None, str]:
    """Lock ``<lock dir>/<domain>.lock``; return (file, "") or (None, who holds it)."""
    import fcntl

    folder = lock_dir()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{domain}.lock"
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except PermissionError:
        return None, "another user"
    fh = os.fdopen(fd, "r+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        try:
            holder = " ".join(fh.read(300).split()) or "an unknown process"
        except OSError:
            holder = "an unknown process"
        fh.close()
        return None, holder
    fh.seek(0)
    fh.truncate(0)
    argv = " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv))
    fh.write(f"pid {os.getpid()} ({argv[:200]})\n")
    fh.flush()
    return fh, ""


def shell_domain() -> int | None:
    """The caller's ``ROS_DOMAIN_ID`` (None if unset or not a number)."""
    text = os.environ.get("ROS_DOMAIN_ID", "").strip()
    try:
        return int(text) if text else None
    except ValueError:
        return None


def claim_domain(requested: int | None = None) -> DomainClaim:
    """Claim ``requested`` exactly, or else a free domain of the private pool that is not the
    shell's ``ROS_DOMAIN_ID``; :class:`DomainError` (one line) if that is impossible."""
    folder = lock_dir()
    if requested is not None:
        if int(requested) not in VALID_DOMAINS:
            raise DomainError(f"ROS domain {requested} is not valid (ROS 2 takes 0..232; "
                              f"private runs use {PRIVATE_POOL.start}..{PRIVATE_POOL.stop - 1})")
        fh, holder = _try_lock(int(requested))
        if fh is None:
            raise DomainError(f"ROS domain {requested} is in use by {holder} (lock "
                              f"{folder / f'{requested}.lock'}); stop that run or choose "
                              "another ROS_DOMAIN_ID")
        return DomainClaim(int(requested), folder / f"{requested}.lock", fh)
    skip = shell_domain()
    pool = [d for d in PRIVATE_POOL if d != skip]
    start = os.getpid() * 7 + next(_claims)
    for offset in range(len(pool)):
        domain = pool[(start + offset) % len(pool)]
        fh, _ = _try_lock(domain)
        if fh is not None:
            return DomainClaim(domain, folder / f"{domain}.lock", fh)
    raise DomainError(f"every private ROS domain ({PRIVATE_POOL.start}..{PRIVATE_POOL.stop - 1}"
                      f", except the shell's {skip}) is held by other runs ({folder})")


def default_stop_signals() -> tuple[int, ...]:
    """SIGINT (Ctrl-C) then SIGTERM; SIGTERM alone where this process ignores SIGINT (a
    background job of a script), since its children inherit that and would ignore it too."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        return (signal.SIGTERM,)
    return (signal.SIGINT, signal.SIGTERM)


def node_env(domain_id: int, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment of a node on ``domain_id``: loopback discovery, unbuffered output."""
    env = dict(os.environ if base is None else base)
    env.update(ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1", RCUTILS_COLORIZED_OUTPUT="0",
               RCUTILS_LOGGING_BUFFERED_STREAM="0")
    return env


# --- graph endpoints -----------------------------------------------------------------------
@dataclass(frozen=True)
class Endpoint:
    """A publisher or subscription the graph must show: on any of ``topics``, of ``node``
    (fully qualified, ``/vehicle_1/agent``) if given, else of anyone, at least ``count``."""

    kind: str  # "publisher" or "subscription"
    topics: tuple[str, ...]
    node: str | None = None
    count: int = 1

    def describe(self) -> str:
        """E.g. ``a publisher of /vehicle_1/agent on /vehicle_1/control``."""
        who = f" of {self.node}" if self.node else ""
        many = f"{self.count} {self.kind}s" if self.count != 1 else f"a {self.kind}"
        return f"{many}{who} on {' or '.join(self.topics)}"


def publisher(topic: str | Sequence[str], node: str | None = None, count: int = 1) -> Endpoint:
    """The graph must show a publisher on ``topic`` (of ``node``, if given)."""
    topics = (topic,) if isinstance(topic, str) else tuple(topic)
    return Endpoint("publisher", topics, node, count)


def subscription(topic: str | Sequence[str], node: str | None = None,
                 count: int = 1) -> Endpoint:
    """The graph must show a subscription on ``topic`` (of ``node``, if given)."""
    topics = (topic,) if isinstance(topic, str) else tuple(topic)
    return Endpoint("subscription", topics, node, count)


class GraphProbe:
    """An rclpy node in a context of its own on one domain, to look at the graph."""

    def __init__(self, domain_id: int, name: str = "rccmarl_graph_probe") -> None:
        import rclpy
        from rclpy.context import Context

        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # the network rule
        self._rclpy = rclpy
        from rccmarl_common import fastdds

        self.context = Context()
        with fastdds.loaded():  # as the nodes (read at a process's first participant)
            rclpy.init(context=self.context, domain_id=domain_id)
            self.node = rclpy.create_node(name, context=self.context)

    def count(self, endpoint: Endpoint) -> int:
        """How many of ``endpoint`` the graph shows now."""
        if endpoint.node is None:
            counter = (self.node.count_publishers if endpoint.kind == "publisher"
                       else self.node.count_subscribers)
            return sum(counter(t) for t in endpoint.topics)
        namespace, _, name = endpoint.node.rpartition("/")
        query = (self.node.get_publisher_names_and_types_by_node
                 if endpoint.kind == "publisher"
                 else self.node.get_subscriber_names_and_types_by_node)
        try:
            names = {topic for topic, _types in query(name, namespace or "/")}
        except Exception:  # noqa: BLE001 - rclpy: no such node (yet)
            return 0
        return sum(1 for t in endpoint.topics if t in names)

    def missing(self, needs: Iterable[Endpoint]) -> list[str]:
        """The endpoints of ``needs`` the graph does not show (yet), described."""
        out = []
        for need in needs:
            have = self.count(need)
            if have < need.count:
                out.append(f"{need.describe()} ({have} seen)")
        return out

    def close(self) -> None:
        """Destroy the node and shut its context down."""
        try:
            self.node.destroy_node()
        finally:
            if self.context.ok():
                self._rclpy.shutdown(context=self.context)

    def __enter__(self) -> GraphProbe:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


# --- processes -----------------------------------------------------------------------------
@dataclass
class ManagedProcess:
    """One process of a :class:`ProcessGroup` (the leader of a process group of its own)."""

    name: str
    cmd: list[str]
    proc: subprocess.Popen[bytes]
    log_path: Path
    stop_requested: bool = False
    #: None until stopped; True if it exited on the first stop signal (or by itself)
    stopped_cleanly: bool | None = None
    #: the signal it finally stopped on (None: it exited by itself)
    stopped_by: str | None = None
    killed: bool = False

    @property
    def pid(self) -> int:
        """Its process id (also its process group's)."""
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        """Exit status, or None while running."""
        return self.proc.poll()

    def running(self) -> bool:
        """True while the process has not exited."""
        return self.proc.poll() is None

    is_running = running

    def log(self) -> str:
        """Everything the process wrote so far (stdout and stderr)."""
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def tail(self, lines: int = 25) -> str:
        """The last ``lines`` lines of the log, indented."""
        text = self.log().rstrip().splitlines()[-lines:]
        return "\n".join("    " + ln for ln in text) or "    (empty log)"

    def exit_text(self) -> str:
        """How it ended, for a report: ``exited with status 0 on SIGINT``."""
        rc = self.returncode
        if rc is None:
            return "still running"
        how = f"killed by {signal.Signals(-rc).name}" if rc < 0 else f"exited with status {rc}"
        if self.killed:
            return f"{how} (did not stop on {self.stopped_by or 'its stop signals'})"
        return how + (f" on {self.stopped_by}" if self.stopped_by else "")

    def signal_group(self, sig: int) -> None:
        """Send ``sig`` to the process's whole group (no error if it is gone)."""
        try:
            os.killpg(self.proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass


class ProcessGroup:
    """Processes on one claimed ROS domain; a context manager that always stops them.

    ``domain``: a :class:`DomainClaim` the caller holds (and releases), or None to claim a
    private one that the group releases on exit. ``stop_signals`` are sent in turn (each waited
    for ``stop_timeout_s``, the later ones ``escalate_timeout_s``) before SIGKILL; by default
    :func:`default_stop_signals`.
    """

    def __init__(self, log_dir: str | os.PathLike[str], domain: DomainClaim | None = None, *,
                 stop_signals: Sequence[int] | None = None,
                 stop_timeout_s: float = 10.0, escalate_timeout_s: float = 3.0,
                 env: Mapping[str, str] | None = None, cwd: str | os.PathLike[str] | None = None,
                 key_file: bool = True, require_ros2: bool = True) -> None:
        if require_ros2 and shutil.which("ros2") is None:
            raise ProcessError("no `ros2` command on PATH: run inside `source ros_ws/env.sh`")
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._own_claim = domain is None
        self.claim = claim_domain() if domain is None else domain
        self.domain_id = self.claim.domain_id
        self.stop_signals = tuple(default_stop_signals() if stop_signals is None
                                  else stop_signals)
        self.stop_timeout_s = float(stop_timeout_s)
        self.escalate_timeout_s = float(escalate_timeout_s)
        self.cwd = Path(cwd) if cwd is not None else None
        self.env = node_env(self.domain_id)
        self.env.update(env or {})
        self.key_file: Path | None = None
        self._key_dir: str | None = None
        if key_file:
            # a message-auth key of the group's own (docs/security.md)
            from rccmarl_common.auth import ENV_KEY_FILE, create_key_file

            # in a private folder of its own, removed at close: never beside the logs, which
            # users share
            self._key_dir = tempfile.mkdtemp(prefix="rccmarl_key_")
            self.key_file = create_key_file(Path(self._key_dir) / "run.key", overwrite=True)
            self.env[ENV_KEY_FILE] = str(self.key_file)
        self.processes: list[ManagedProcess] = []
        #: the class of the processes it starts (a subclass may add waits, as the harness does)
        self.process_class: type[ManagedProcess] = ManagedProcess
        self._closed = False

    # --- context ---------------------------------------------------------------------------
    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> list[str]:
        """Stop every process still running, release an own domain claim; return the names
        of processes that had to be killed (idempotent)."""
        try:
            killed = self.stop_all()
        finally:
            if self._own_claim and not self._closed:
                self.claim.release()
            if self._key_dir is not None:
                shutil.rmtree(self._key_dir, ignore_errors=True)
                self._key_dir = None
            self._closed = True
        return killed

    # --- starting ------------------------------------------------------------------------
    def start(self, name: str, package: str, executable: str, *,
              params: Mapping[str, Any] | None = None, remaps: Mapping[str, str] | None = None,
              namespace: str | None = None, args: Sequence[str] = (),
              env: Mapping[str, str] | None = None) -> ManagedProcess:
        """Start ``ros2 run package executable [args] --ros-args -p ... -r ...``."""
        cmd = ros2_run_command(package, executable, params=params, remaps=remaps,
                               namespace=namespace, args=args)
        return self.start_command(cmd, name=name, env=env)

    def start_command(self, cmd: Sequence[str], *, name: str,
                      env: Mapping[str, str] | None = None,
                      log_name: str | None = None) -> ManagedProcess:
        """Start any command in the group (its environment, a log file, cleanup)."""
        if self._closed:
            raise ProcessError(f"cannot start {name}: the process group is closed")
        log_path = self.log_dir / f"{log_name or name}.log"
        full_env = dict(self.env)
        full_env.update(env or {})
        with open(log_path, "wb") as log_file:
            try:
                proc = subprocess.Popen(list(cmd), stdout=log_file, stderr=subprocess.STDOUT,
                                        stdin=subprocess.DEVNULL, env=full_env, cwd=self.cwd,
                                        start_new_session=True)
            except OSError as exc:
                raise ProcessError(f"cannot start {name} ({cmd[0]}): {exc.strerror}") from None
        node = self.process_class(name, list(cmd), proc, log_path)
        self.processes.append(node)
        return node

    # --- watching --------------------------------------------------------------------------
    def check_alive(self, procs: Iterable[ManagedProcess]) -> None:
        """ProcessError (with its log tail) if one of ``procs`` has exited."""
        for p in procs:
            if not p.running():
                raise ProcessError(f"{p.name} exited early ({p.exit_text()}) "
                                   f"[{' '.join(p.cmd)}]; log tail ({p.log_path}):\n{p.tail()}")

    def wait_exit(self, proc: ManagedProcess, timeout_s: float,
                  watch: Sequence[ManagedProcess] = ()) -> int:
        """Wait for ``proc`` to exit by itself while every ``watch`` process keeps running."""
        deadline = time.monotonic() + timeout_s
        while proc.running():
            self.check_alive(watch)
            if time.monotonic() > deadline:
                raise ProcessError(f"{proc.name} still running after {timeout_s:.0f} s; log "
                                   f"tail ({proc.log_path}):\n{proc.tail()}")
            time.sleep(0.05)
        return int(proc.proc.returncode)

    def wait_ready(self, needs: Iterable[Endpoint], timeout_s: float,
                   watch: Sequence[ManagedProcess] = (), settle_s: float = 0.0,
                   probe: GraphProbe | None = None) -> None:
        """Wait until the group's graph shows every endpoint of ``needs`` (then ``settle_s``
        more, for them to match each other); ProcessError if a ``watch`` process exits first
        or the time runs out, naming what is missing."""
        needs = list(needs)
        own = probe is None
        graph = GraphProbe(self.domain_id) if probe is None else probe
        try:
            deadline = time.monotonic() + timeout_s
            while True:
                missing = graph.missing(needs)
                if not missing:
                    break
                self.check_alive(watch)
                if time.monotonic() > deadline:
                    alive = ", ".join(f"{p.name} ({p.exit_text()})" for p in watch)
                    raise ProcessError(f"not ready within {timeout_s:.0f} s: missing "
                                       f"{'; '.join(missing)}" + (f"; {alive}" if alive else ""))
                time.sleep(0.05)
            if settle_s > 0:
                time.sleep(settle_s)
        finally:
            if own:
                graph.close()

    # --- stopping --------------------------------------------------------------------------
    def stop(self, proc: ManagedProcess, timeout_s: float | None = None) -> int:
        """Stop one process (and its group); return its exit status."""
        self._stop_many([proc], timeout_s)
        return int(proc.proc.returncode)

    def stop_all(self, timeout_s: float | None = None) -> list[str]:
        """Stop every process at once (they wind down in parallel); return the names of those
        that had to be killed."""
        return self._stop_many(self.processes, timeout_s)

    def kill(self, proc: ManagedProcess) -> None:
        """SIGKILL a process group now (a crash, as far as its peers can tell)."""
        proc.stop_requested = True
        proc.stopped_cleanly = True
        proc.stopped_by = "SIGKILL"
        proc.signal_group(signal.SIGKILL)
        proc.proc.wait(timeout=5.0)

    def pause(self, proc: ManagedProcess) -> None:
        """SIGSTOP a process group: a hung node (alive, matched, reading nothing)."""
        proc.signal_group(signal.SIGSTOP)

    def _stop_many(self, procs: Sequence[ManagedProcess], timeout_s: float | None) -> list[str]:
        first_timeout = self.stop_timeout_s if timeout_s is None else float(timeout_s)
        pending = [p for p in procs if p.running()]
        for p in pending:
            p.stop_requested = True
        for i, sig in enumerate(self.stop_signals):
            if not pending:
                break
            for p in pending:
                p.signal_group(sig)
                p.stopped_by = signal.Signals(sig).name
            deadline = time.monotonic() + (first_timeout if i == 0 else self.escalate_timeout_s)
            while pending and time.monotonic() < deadline:
                pending = [p for p in pending if p.running()]
                if pending:
                    time.sleep(0.02)
            pending = [p for p in pending if p.running()]
            if i == 0:
                for p in pending:
                    p.stopped_cleanly = False
        killed = []
        for p in pending:
            p.signal_group(signal.SIGKILL)
            p.stopped_cleanly = False
            p.killed = True
            killed.append(p.name)
        for p in procs:
            try:
                p.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:  # pragma: no cover - SIGKILL cannot be ignored
                pass
            if p.stopped_cleanly is None:
                p.stopped_cleanly = True
            p.signal_group(signal.SIGKILL)  # what is left of its group (children), if any
        return killed

    def problems(self) -> list[str]:
        """Crashed processes (exited by themselves, non-zero) and processes that would not
        stop on the first stop signal."""
        first = signal.Signals(self.stop_signals[0]).name if self.stop_signals else "a signal"
        out = []
        for p in self.processes:
            if p.stopped_cleanly is False:
                out.append(f"{p.name} did not stop on {first} within the timeout"
                           + (" and was killed" if p.killed else ""))
            rc = p.returncode
            if not p.stop_requested and rc not in (None, 0):
                out.append(f"{p.name} crashed (exit status {rc})")
        return out
