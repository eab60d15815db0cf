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
    """``allow(text, now_s)``: True for a new kind, or a kind last allowed >= period_s ago;
    ``let_through`` also says how many repeats were held back meanwhile."""

    def __init__(self, period_s: float = 1.0, max_kinds: int = 256) -> None:
        if not period_s >= 0.0:
            raise ValueError(f"period_s must be >= 0, got {period_s!r}")
        self.period_s = period_s
        self.max_kinds = max_kinds
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}  # per kind: repeats held back since it was let through

    def allow(self, text: str, now_s: float) -> bool:
        """True when ``text`` may be logged now (see :meth:`let_through`)."""
        return self.let_through(text, now_s) is not None

    def let_through(self, text: str, now_s: float) -> int | None:
        """None while ``text``'s kind was let through less than ``period_s`` ago (the call is
        counted as held back); otherwise the number of its repeats held back since it was
        last let through (0 for a new kind), so a problem that repeats every tick can be told
        once and then as a count."""
        kind = warning_kind(text)
        last = self._last.get(kind)
        if last is not None and now_s - last < self.period_s:
            self._held[kind] = self._held.get(kind, 0) + 1
            return None
        if last is None and len(self._last) >= self.max_kinds:
            # bounded memory: forget the kind allowed longest ago
            oldest = min(self._last, key=self._last.__getitem__)
            del self._last[oldest]
            self._held.pop(oldest, None)
        self._last[kind] = now_s
        return self._held.pop(kind, 0)
