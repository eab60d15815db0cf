"""Warning throttling by kind of problem, not by call site (pure; the nodes log what it allows).

rclpy's ``throttle_duration_sec`` throttles per line of code: when two different problems are
reported from the same line within the period, the second is never seen (a priming tick's
"attack did not finish" hid a later "its state did not arrive"). Here a warning's *kind* is its
text with the changing numbers (ticks, stamps, counts) blanked, vehicle ids kept: a new kind is
always let through, a repeat of a kind at most once per ``period_s``.
"""

from __future__ import annotations

import re

_NUMBER = re.compile(r"(?<!vehicle )\b\d+(?:\.\d+)?\b")
_VEHICLE_LIST = re.compile(r"vehicle\(s\) \[[\d, ]*\]")


def warning_kind(text: str) -> str:
    """``text`` with every number blanked except vehicle ids: one after "vehicle " or every
    one of a list "vehicle(s) [2, 3]" (another set of vehicles is another kind)."""
    parts, pos = [], 0
    for match in _VEHICLE_LIST.finditer(text):
        parts += [_NUMBER.sub("#", text[pos:match.start()]), match.group(0)]
        pos = match.end()
    parts.append(_NUMBER.sub("#", text[pos:]))
    return "".join(parts)


class KindThrottle:
    """``allow(text, now_s)``: True for a new kind, or a kind last allowed >= period_s ago."""

    def __init__(self, period_s: float = 1.0, max_kinds: int = 256) -> None:
        if not period_s >= 0.0:
            raise ValueError(f"period_s must be >= 0, got {period_s!r}")
        self.period_s = period_s
        self.max_kinds = max_kinds
        self._last: dict[str, float] = {}

    def allow(self, text: str, now_s: float) -> bool:
        kind = warning_kind(text)
        last = self._last.get(kind)
        if last is not None and now_s - last < self.period_s:
            return False
        if last is None and len(self._last) >= self.max_kinds:
            # bounded memory: forget the kind allowed longest ago
            del self._last[min(self._last, key=self._last.__getitem__)]
        self._last[kind] = now_s
        return True


class RepeatCounter:
    """A problem that repeats every tick (a neighbour on another checkpoint): the first one of a
    kind is told in full, the repeats only as a count, at most once per ``period_s``.

    ``note(kind, now_s)`` returns None (stay quiet), 0 (the first of this kind: tell it) or the
    number of repeats since the kind was last told.
    """

    def __init__(self, period_s: float = 10.0) -> None:
        if not period_s >= 0.0:
            raise ValueError(f"period_s must be >= 0, got {period_s!r}")
        self.period_s = period_s
        self._told: dict[str, float] = {}
        self._since: dict[str, int] = {}

    def note(self, kind: str, now_s: float) -> int | None:
        if kind not in self._told:
            self._told[kind], self._since[kind] = now_s, 0
            return 0
        self._since[kind] += 1
        if now_s - self._told[kind] < self.period_s:
            return None
        count, self._since[kind], self._told[kind] = self._since[kind], 0, now_s
        return count
