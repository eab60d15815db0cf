"""Pure core of the ``ros2`` stand-in's graph verbs: messages <-> YAML, rates, parameters, bags.

Nothing here imports rclpy or a message package: messages are handled through the rosidl
introspection every generated Python message has (``get_fields_and_field_types()`` and the
field attributes), so the same functions serve any type, and are tested without ROS.
:mod:`rccmarl_common.ros2cli` is the thin rclpy shell around them.
"""

from __future__ import annotations

import array
import math
import re
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import yaml

__all__ = [
    "CliError", "to_plain", "to_yaml", "fill_message", "parse_yaml_mapping", "get_field",
    "RateWindow", "parse_parameter_value", "describe_parameter", "bag_info_text",
    "split_type_name", "qos_for_publishers", "bag_info_from_metadata",
]

#: rosidl's float field type names (``float`` is float32); an int given for them is converted
_FLOAT_TYPES = {"float", "double", "long double", "float32", "float64"}
_SEQUENCE = re.compile(r"^sequence<([^,>]+)(?:, *\d+)?>$")
_ARRAY = re.compile(r"^(.+)\[(\d+)\]$")
_TYPE_NAME = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)/(msg|srv|action)/([A-Za-z][A-Za-z0-9_]*)$")


class CliError(Exception):
    """Bad input to a ``ros2`` verb; the message is printed as one line and the exit is 1."""


def split_type_name(name: str, kind: str) -> tuple[str, str]:
    """``pkg/msg/Type`` (or ``pkg/Type``) -> (``pkg.msg`` module, ``Type``); checks ``kind``."""
    parts = name.split("/")
    if len(parts) == 2:
        parts = [parts[0], kind, parts[1]]
    match = _TYPE_NAME.match("/".join(parts))
    if match is None or match.group(2) != kind:
        raise CliError(f"The passed {'message' if kind == 'msg' else 'service'} type "
                       f"'{name}' is invalid: expected <package>/{kind}/<Type>")
    return f"{match.group(1)}.{kind}", match.group(3)


def _element_type(field_type: str) -> str | None:
    """The element type of a sequence or array field type, None for a scalar field."""
    for pattern in (_SEQUENCE, _ARRAY):
        match = pattern.match(field_type)
        if match:
            return match.group(1)
    return None


def _is_message(value: Any) -> bool:
    return hasattr(value, "get_fields_and_field_types")


def to_plain(value: Any, *, truncate_length: int | None = 128, no_arr: bool = False,
             no_str: bool = False, field_type: str = "") -> Any:
    """A message (or field value) as nested dicts, lists and scalars, ready for YAML.

    Sequences and strings longer than ``truncate_length`` keep their first elements followed by
    ``'...'`` (None: never truncate); ``no_arr`` / ``no_str`` replace arrays / strings by a
    short description, as ``ros2 topic echo`` does.
    """
    kw = {"truncate_length": truncate_length, "no_arr": no_arr, "no_str": no_str}
    if _is_message(value):
        types = value.get_fields_and_field_types()
        return {name: to_plain(getattr(value, name), field_type=ftype, **kw)  # type: ignore
                for name, ftype in types.items()}
    if isinstance(value, str):
        if no_str:
            return f"<string length: <{len(value)}>>"
        if truncate_length is not None and len(value) > truncate_length:
            return value[:truncate_length] + "..."
        return value
    if isinstance(value, (bytes, bytearray)):  # a `byte` field or sequence
        value = list(value)
    if hasattr(value, "tolist") and not isinstance(value, (int, float, bool)):
        value = value.tolist()  # numpy arrays (fixed arrays) and numpy scalars
    elif isinstance(value, array.array):
        value = value.tolist()  # sequences of numbers
    if isinstance(value, (list, tuple)):
        if no_arr:
            kind = "array" if _ARRAY.match(field_type) else "sequence"
            return f"<{kind} type: {_element_type(field_type) or '?'}, length: {len(value)}>"
        element = _element_type(field_type) or ""
        items = [to_plain(v, field_type=element, **kw) for v in value]  # type: ignore[arg-type]
        if truncate_length is not None and len(items) > truncate_length:
            return items[:truncate_length] + ["..."]
        return items
    if isinstance(value, float) and not math.isfinite(value):
        return value  # YAML writes .nan / .inf
    return value


def to_yaml(plain: Any, *, flow_style: bool = False) -> str:
    """YAML text of :func:`to_plain`'s result in ros2cli's layout (block style, field order)."""
    if not isinstance(plain, (dict, list)):
        return yaml.safe_dump(plain, default_flow_style=flow_style, explicit_end=False)\
            .removesuffix("...\n")
    return yaml.safe_dump(plain, default_flow_style=flow_style, sort_keys=False,
                          allow_unicode=True, width=100000)


def get_field(msg: Any, path: str) -> tuple[Any, str]:
    """The value of ``a.b.c`` in ``msg`` and its field type (``--field`` of echo)."""
    value, ftype = msg, ""
    for part in path.split("."):
        if not _is_message(value) or part not in value.get_fields_and_field_types():
            raise CliError(f"Invalid field '{path}': '{part}' is not a field of "
                           f"{type(value).__name__}")
        ftype = value.get_fields_and_field_types()[part]
        value = getattr(value, part)
    return value, ftype


def parse_yaml_mapping(text: str, what: str) -> dict[str, Any]:
    """A YAML mapping given on the command line (``"{seed: 3}"``); '' or '{}' = empty."""
    try:
        data = yaml.safe_load(text) if text.strip() else {}
    except yaml.YAMLError as exc:
        first = str(exc).splitlines()[0] if str(exc) else "invalid YAML"
        raise CliError(f"the {what} {text!r} is not valid YAML: {first}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise CliError(f"the {what} must be a YAML mapping like \"{{field: value}}\", "
                       f"got {text!r}")
    return data


_INT_RANGES = {f"{sign}int{bits}": ((0, 2**bits - 1) if sign else (-2**(bits - 1),
                                                                    2**(bits - 1) - 1))
               for sign in ("", "u") for bits in (8, 16, 32, 64)}


def _check_scalar(name: str, field_type: str, value: Any) -> Any:
    """``value`` for a primitive field, converted (int -> float) or rejected with a message.

    The generated setters do not check types in every build (a str given for an int64 field
    crashes the C conversion at publish time), so this checks them first.
    """
    base = field_type.split("<")[0]
    if field_type in _FLOAT_TYPES:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise CliError(f"field '{name}' ({field_type}) must be a number, got {value!r}")
        return float(value)
    if field_type in _INT_RANGES:
        low, high = _INT_RANGES[field_type]
        if isinstance(value, bool) or not isinstance(value, int):
            raise CliError(f"field '{name}' ({field_type}) must be an integer, got {value!r}")
        if not low <= value <= high:
            raise CliError(f"field '{name}' ({field_type}) must be in [{low}, {high}], got "
                           f"{value}")
        return value
    if field_type == "boolean" and not isinstance(value, bool):
        raise CliError(f"field '{name}' (boolean) must be true or false, got {value!r}")
    if base in ("string", "wstring") and not isinstance(value, str):
        raise CliError(f"field '{name}' ({field_type}) must be a string, got {value!r}")
    return value


def fill_message(msg: Any, values: Mapping[str, Any],
                 make: Callable[[str], Any] | None = None, *, where: str = "") -> None:
    """Set ``msg``'s fields from a nested mapping (the YAML of ``ros2 service call``).

    Unknown fields and values of the wrong type raise :class:`CliError` naming the field.
    ``make(type_name)`` builds an empty message of a nested type (``pkg/Type``), needed only
    for sequences of messages.
    """
    types = msg.get_fields_and_field_types()
    for key, value in values.items():
        name = f"{where}{key}"
        if key not in types:
            raise CliError(f"field '{name}' does not exist in {type(msg).__name__} (fields: "
                           f"{', '.join(types) or 'none'})")
        ftype = types[key]
        current = getattr(msg, key)
        if _is_message(current):
            if not isinstance(value, dict):
                raise CliError(f"field '{name}' is a {ftype} message: give a mapping")
            fill_message(current, value, make, where=f"{name}.")
            continue
        element = _element_type(ftype)
        if element is not None:
            if not isinstance(value, list):
                raise CliError(f"field '{name}' is a {ftype}: give a list")
            if "/" in element:
                if make is None:
                    raise CliError(f"field '{name}': cannot build {element} messages here")
                items = []
                for i, item in enumerate(value):
                    sub = make(element)
                    if not isinstance(item, dict):
                        raise CliError(f"field '{name}[{i}]' is a {element} message: give a "
                                       "mapping")
                    fill_message(sub, item, make, where=f"{name}[{i}].")
                    items.append(sub)
                value = items
            else:
                value = [_check_scalar(f"{name}[{i}]", element, v) for i, v in enumerate(value)]
            fixed = _ARRAY.match(ftype)
            if fixed and len(value) != int(fixed.group(2)):
                raise CliError(f"field '{name}' ({ftype}) needs {fixed.group(2)} elements, got "
                               f"{len(value)}")
        else:
            value = _check_scalar(name, ftype, value)
        try:
            setattr(msg, key, value)
        except (AssertionError, TypeError, ValueError) as exc:
            detail = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise CliError(f"field '{name}' ({ftype}) cannot be {value!r}: {detail}") from None


# --- topic hz ----------------------------------------------------------------------------------

@dataclass
class RateStats:
    """Statistics of the intervals between the messages in the window."""

    rate_hz: float
    min_s: float
    max_s: float
    std_s: float
    window: int

    def text(self) -> str:
        """The two lines ``ros2 topic hz`` prints."""
        return (f"average rate: {self.rate_hz:.3f}\n\tmin: {self.min_s:.3f}s max: "
                f"{self.max_s:.3f}s std dev: {self.std_s:.5f}s window: {self.window}")


class RateWindow:
    """Arrival times of the last ``window`` messages and the rate they show."""

    def __init__(self, window: int = 10000) -> None:
        if window < 2:
            raise CliError(f"window {window} must be at least 2 messages")
        self.times: deque[float] = deque(maxlen=window)
        self.received = 0

    def add(self, t_s: float) -> None:
        """Record one message received at ``t_s`` (seconds on a monotonic clock)."""
        self.times.append(t_s)
        self.received += 1

    def stats(self) -> RateStats | None:
        """Rate over the window; None until two messages arrived."""
        if len(self.times) < 2:
            return None
        t = list(self.times)
        gaps = [b - a for a, b in zip(t, t[1:])]
        mean = (t[-1] - t[0]) / len(gaps)
        std = math.sqrt(sum((g - mean) ** 2 for g in gaps) / len(gaps))
        rate = 1.0 / mean if mean > 0 else math.inf
        return RateStats(rate, min(gaps), max(gaps), std, len(t))


# --- parameters --------------------------------------------------------------------------------

def parse_parameter_value(text: str) -> Any:
    """A ``ros2 param set`` value: YAML scalars and lists typed (``true``, ``3``, ``0.5``,
    ``[1, 2]``), anything else a string. Lists must hold one type."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    if value is None or isinstance(value, (dict, set)):
        return text
    if isinstance(value, list):
        if not value:
            raise CliError("an empty list has no type; ROS parameters need at least one "
                           "element")
        kinds = {bool if isinstance(v, bool) else type(v) for v in value}
        if kinds == {int, float}:
            return [float(v) for v in value]
        if len(kinds) != 1 or not kinds <= {bool, int, float, str}:
            raise CliError(f"list {text!r} mixes types; a parameter list has one type")
    elif not isinstance(value, (bool, int, float, str)):
        return text  # dates and other YAML types stay the text the user typed
    return value


#: ``rcl_interfaces/msg/ParameterType`` number -> (label, field of ParameterValue)
_PARAMETER_TYPES = {
    1: ("Boolean value is:", "bool_value"),
    2: ("Integer value is:", "integer_value"),
    3: ("Double value is:", "double_value"),
    4: ("String value is:", "string_value"),
    5: ("Byte values are:", "byte_array_value"),
    6: ("Boolean values are:", "bool_array_value"),
    7: ("Integer values are:", "integer_array_value"),
    8: ("Double values are:", "double_array_value"),
    9: ("String values are:", "string_array_value"),
}


def describe_parameter(value: Any, *, hide_type: bool = False) -> str:
    """The line ``ros2 param get`` prints for an ``rcl_interfaces/msg/ParameterValue``."""
    if value.type not in _PARAMETER_TYPES:
        return "Parameter not set."
    label, attr = _PARAMETER_TYPES[value.type]
    raw = getattr(value, attr)
    shown = to_plain(raw, truncate_length=None)
    if isinstance(raw, (bytes, bytearray)) or (isinstance(shown, list)):
        shown = list(shown)
    text = str(shown)
    return text if hide_type else f"{label} {text}"


# --- QoS matching --------------------------------------------------------------------------------

def qos_for_publishers(reliabilities: Sequence[str], durabilities: Sequence[str]
                       ) -> tuple[str, str]:
    """Reliability and durability a subscriber needs to match every publisher it sees.

    Best effort if any publisher is best effort (a reliable reader would not match it),
    transient local only if every publisher is (to get their latched samples).
    """
    reliability = "best_effort" if "best_effort" in reliabilities else "reliable"
    durability = ("transient_local" if durabilities and
                  all(d == "transient_local" for d in durabilities) else "volatile")
    return reliability, durability


# --- bag info ----------------------------------------------------------------------------------

def _human_size(size: int) -> str:
    value = float(size)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if value < 1024 or unit == "GiB":
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    return f"{value:.1f} GiB"  # not reached


def _stamp(ns: int) -> str:
    sec, rem = divmod(ns, 1_000_000_000)
    wall = time.strftime("%b %e %Y %H:%M:%S", time.localtime(sec))
    return f"{wall}.{rem:09d} ({sec}.{rem:09d})"


def bag_info_text(*, files: Sequence[str], size_bytes: int, storage_id: str, ros_distro: str,
                  start_ns: int, end_ns: int, topics: Sequence[tuple[str, str, int, str]]
                  ) -> str:
    """``ros2 bag info``'s report; ``topics`` holds (name, type, count, serialization)."""
    pad = 19
    lines = [
        "Files:".ljust(pad) + ("\n" + " " * pad).join(files),
        "Bag size:".ljust(pad) + _human_size(size_bytes),
        "Storage id:".ljust(pad) + storage_id,
        "ROS Distro:".ljust(pad) + (ros_distro or "unknown"),
    ]
    duration = max(0, end_ns - start_ns)
    lines.append("Duration:".ljust(pad) + f"{duration // 1_000_000_000}."
                 f"{duration % 1_000_000_000:09d}s")
    if topics:
        lines.append("Start:".ljust(pad) + _stamp(start_ns))
        lines.append("End:".ljust(pad) + _stamp(end_ns))
    lines.append("Messages:".ljust(pad) + str(sum(t[2] for t in topics)))
    rows = [f"Topic: {name} | Type: {kind} | Count: {count} | Serialization Format: {fmt}"
            for name, kind, count, fmt in sorted(topics)]
    lines.append("Topic information: " + ("\n" + " " * pad).join(rows))
    return "\n".join(lines)


def bag_info_from_metadata(metadata: Mapping[str, Any], file_sizes: Mapping[str, int]) -> str:
    """:func:`bag_info_text` of a parsed rosbag2 ``metadata.yaml`` and its files' sizes.

    Raises :class:`CliError` when a required entry is missing (not a rosbag2 metadata file).
    """
    try:
        info = metadata["rosbag2_bagfile_information"]
        files = [str(f) for f in info.get("relative_file_paths") or []]
        start = int(info["starting_time"]["nanoseconds_since_epoch"])
        duration = int(info["duration"]["nanoseconds"])
        topics = [(str(t["topic_metadata"]["name"]), str(t["topic_metadata"]["type"]),
                   int(t["message_count"]),
                   str(t["topic_metadata"].get("serialization_format", "cdr")))
                  for t in info.get("topics_with_message_count") or []]
    except (KeyError, TypeError, ValueError) as exc:
        raise CliError(f"metadata.yaml is not rosbag2 bag information (missing {exc})") from None
    return bag_info_text(files=files, size_bytes=sum(file_sizes.get(f, 0) for f in files),
                         storage_id=str(info.get("storage_identifier", "")),
                         ros_distro=str(info.get("ros_distro", "")), start_ns=start,
                         end_ns=start + duration, topics=topics)
