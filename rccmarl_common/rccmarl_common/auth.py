"""Message authentication for the lockstep system: HMAC-SHA256 tags with a per-run key file.

The PyPI Fast DDS build has no DDS security plugins (no SROS2 enclaves), and rclpy's
MessageInfo names no publisher, so a subscriber cannot tell who wrote a message. This module
gives the three messages that *drive* the system, ``VehicleControl`` (it moves a vehicle),
``EncodedFeatures`` (a neighbour's input to the policy) and ``VehicleState`` (the sim's
tick, which an agent acts on), an HMAC-SHA256 tag in their
``auth_tag`` field, computed over a canonical packing of every other field (header stamp and
frame, ids, episode, tick, the values) under a 32-byte key shared by the system's own nodes
through a key file of mode 0600. A receiver recomputes the tag and rejects a message whose tag
is missing or wrong. Replays are bounded by the lockstep itself: a tag covers episode, tick and
stamp, and the receivers accept only the tick they are waiting for.

Pure Python (hmac, hashlib, struct): no rclpy, no message modules; a message is anything with
the attributes named below, so the same code tags rclpy messages and test doubles. The threat
model and what is not protected (camera frames, step info) are in docs/security.md.
"""

from __future__ import annotations

import array
import hashlib
import hmac
import os
import secrets
import stat
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["AuthError", "Authenticator", "ENV_KEY_FILE", "KEY_BYTES", "create_key_file",
           "load_key", "payload", "resolve_key_file", "tag"]

#: environment variable naming the key file when a node's ``auth_key_file`` parameter is empty
ENV_KEY_FILE = "RCCMARL_AUTH_KEY_FILE"
KEY_BYTES = 32
_DOMAIN = b"rccmarl-auth-v1\0"

# Field packing of each authenticated message: (attribute, struct code). "s" = string, "F" =
# float32 sequence; float32 fields pack as "f", so the tag over what the sender set equals the
# tag over what the receiver decoded (both are rounded to float32 the same way).
_HEADER = (("header.stamp.sec", "i"), ("header.stamp.nanosec", "I"), ("header.frame_id", "s"))
_SPECS: dict[str, tuple[tuple[str, str], ...]] = {
    "control": _HEADER + (
        ("vehicle_id", "I"), ("episode", "I"), ("tick", "I"), ("steer", "f"),
        ("throttle", "f"), ("raw_action", "F"), ("log_prob", "f"), ("value", "f"),
        ("safety", "f"), ("deterministic", "?"), ("neighbours_used", "B"),
        ("neighbours_timed_out", "?"), ("checkpoint_id", "s")),
    "features": _HEADER + (
        ("vehicle_id", "I"), ("episode", "I"), ("tick", "I"), ("checkpoint_id", "s"),
        ("x_m", "d"), ("y_m", "d"), ("done", "?"), ("features", "F")),
    "state": _HEADER + (
        ("vehicle_id", "I"), ("episode", "I"), ("tick", "I"), ("throttle", "f"),
        ("velocity_mps", "f"), ("steer", "f"), ("center_offset_m", "f"),
        ("heading_error_rad", "f"), ("x_m", "d"), ("y_m", "d"), ("yaw_rad", "d"),
        ("length_m", "f"), ("width_m", "f"), ("goal_x_m", "d"), ("goal_y_m", "d"),
        ("distance_to_goal_m", "f"), ("route_progress", "f"), ("status", "B"), ("done", "?")),
}
KINDS = tuple(_SPECS)


class AuthError(Exception):
    """A key file is missing, unreadable, too open, or malformed; or a message cannot be
    packed for its tag."""


def _get(msg: Any, dotted: str) -> Any:
    value = msg
    for part in dotted.split("."):
        value = getattr(value, part)
    return value


def payload(kind: str, msg: Any) -> bytes:
    """The canonical bytes the tag of ``msg`` (a ``kind`` message) is computed over.

    Raises AuthError when a field cannot be packed (e.g. a value outside float32's range).
    """
    if kind not in _SPECS:
        raise AuthError(f"unknown message kind {kind!r}; one of {KINDS}")
    parts = [_DOMAIN, kind.encode(), b"\0"]
    try:
        for name, code in _SPECS[kind]:
            value = _get(msg, name)
            if code == "s":
                raw = str(value).encode("utf8")
                parts += [struct.pack("<I", len(raw)), raw]
            elif code == "F":
                seq = [float(v) for v in value]
                parts += [struct.pack("<I", len(seq)), struct.pack(f"<{len(seq)}f", *seq)]
            elif code == "?":
                parts.append(struct.pack("<?", bool(value)))
            elif code in "fd":
                parts.append(struct.pack(f"<{code}", float(value)))
            else:
                parts.append(struct.pack(f"<{code}", int(value)))
    except (struct.error, OverflowError, TypeError, ValueError, AttributeError) as exc:
        raise AuthError(f"{kind} message cannot be packed for its tag: {exc}") from None
    return b"".join(parts)


def tag(key: bytes, kind: str, msg: Any) -> bytes:
    """HMAC-SHA256 of the message's canonical payload (32 bytes)."""
    return hmac.new(key, payload(kind, msg), hashlib.sha256).digest()


def resolve_key_file(parameter: str) -> str:
    """The key file a node uses: its ``auth_key_file`` parameter, else ``$RCCMARL_AUTH_KEY_FILE``
    ("" when neither is set)."""
    return parameter or os.environ.get(ENV_KEY_FILE, "")


def create_key_file(path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """Write a fresh random key to ``path`` with mode 0600 (created atomically, never readable
    by others); AuthError if it exists and ``overwrite`` is false."""
    p = Path(path)
    if p.exists() and not overwrite:
        raise AuthError(f"key file {p} exists already; pass --overwrite to replace it (every "
                        "running node must then be restarted with the new key)")
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.write(fd, secrets.token_hex(KEY_BYTES).encode() + b"\n")
        os.fchmod(fd, 0o600)  # whatever the umask
    finally:
        os.close(fd)
    os.replace(tmp, p)
    return p


def load_key(path: str | os.PathLike[str]) -> bytes:
    """Read a key file made by :func:`create_key_file`; AuthError naming what is wrong."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise AuthError(f"key file {p} does not exist; create it with "
                        f"`ros2 run sim_node keygen {p}`") from None
    except OSError as exc:
        raise AuthError(f"key file {p} cannot be read: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise AuthError(f"key file {p} is not a regular file")
    if st.st_mode & 0o077:
        raise AuthError(f"key file {p} is readable by others (mode "
                        f"{stat.S_IMODE(st.st_mode):04o}); run `chmod 600 {p}`")
    try:
        text = p.read_text(encoding="ascii").strip()
        key = bytes.fromhex(text)
    except (OSError, UnicodeDecodeError, ValueError):
        raise AuthError(f"key file {p} is not a key made by `ros2 run sim_node keygen` "
                        f"({2 * KEY_BYTES} hex digits)") from None
    if len(key) != KEY_BYTES:
        raise AuthError(f"key file {p} holds {len(key)} bytes, a key has {KEY_BYTES}; "
                        "recreate it with `ros2 run sim_node keygen --overwrite`")
    return key


@dataclass(frozen=True)
class Authenticator:
    """Signs and checks tags with one key; ``key=None`` = authentication off (opt-out):
    nothing is signed and every message is accepted."""

    key: bytes | None

    @classmethod
    def from_parameters(cls, enabled: bool, key_file: str) -> Authenticator:
        """The authenticator of a node with parameters ``authenticate`` and ``auth_key_file``."""
        if not enabled:
            return cls(None)
        path = resolve_key_file(key_file)
        if not path:
            raise AuthError(
                f"authenticate is on but no key file is given: set -p auth_key_file:=PATH or "
                f"${ENV_KEY_FILE} (create one with `ros2 run sim_node keygen PATH`), or "
                "-p authenticate:=false to accept unsigned messages")
        return cls(load_key(path))

    @property
    def enabled(self) -> bool:
        """True when messages are signed and checked."""
        return self.key is not None

    def sign(self, kind: str, msg: Any) -> None:
        """Set ``msg.auth_tag`` (left empty when authentication is off)."""
        if self.key is not None:
            msg.auth_tag = array.array("B", tag(self.key, kind, msg))

    def check(self, kind: str, msg: Any) -> str:
        """"" when ``msg`` may be used, else why not (missing or wrong tag)."""
        if self.key is None:
            return ""
        got = bytes(_as_bytes(getattr(msg, "auth_tag", b"")))
        if not got:
            return "it carries no auth tag (not written by this system's nodes)"
        try:
            want = tag(self.key, kind, msg)
        except AuthError as exc:
            return str(exc)
        if not hmac.compare_digest(got, want):
            return "its auth tag is wrong (forged, altered, or signed with another run's key)"
        return ""


def _as_bytes(value: Any) -> bytes:
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value)
    if isinstance(value, Sequence) or hasattr(value, "tobytes"):
        try:
            return bytes(value)
        except (TypeError, ValueError):
            return b""
    return b""

