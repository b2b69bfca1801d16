"""The coherent-set assembler: decoded sensor frames -> the newest complete sample set.

Part of the bus contract (the DBC's sample counter and measurement names): the
daemon's loop assembles frame by frame with :class:`Assembler`, and replay
(:mod:`hexapose.replay.resolve`) uses the same class and the same
:func:`required_names`, so a log re-solves from exactly the sets the daemon saw.

Times: ``arrival`` is monotonic seconds (the loop's clock); ``frame.timestamp``
is the bus receive timestamp (python-can's, seconds).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Mapping, Protocol, Sequence

from hexapose.solvers.geometry import Geometry


class FrameLike(Protocol):
    """What the loop needs of a decoded input frame (``hexapose.dbc.codec.SensorFrame``)."""

    sample: int
    timestamp: float
    arbitration_id: int
    values: Mapping[str, float]




@dataclass(frozen=True)
class SampleSet:
    """All required readings of one sampling instant.

    sample: the shared sample counter.  values: measurement name -> SI value.
    completed: monotonic time (s) the last required frame arrived.
    newest_rx: the newest bus receive timestamp among its frames (python-can, s).
    """

    sample: int
    values: Mapping[str, float]
    completed: float
    newest_rx: float


_new = object.__new__


def _sample_set(sample: int, values: Mapping[str, float], completed: float, newest_rx: float) -> SampleSet:
    """SampleSet(...) without the frozen dataclass's one ``object.__setattr__`` per field (once per set)."""
    s = _new(SampleSet)
    s.__dict__.update(sample=sample, values=values, completed=completed, newest_rx=newest_rx)
    return s


class _Pending:
    __slots__ = ("values", "missing", "newest_rx", "first")

    def __init__(self, required: frozenset[str], first: float):
        self.values: dict[str, float] = {}
        self.missing = set(required)
        self.newest_rx = -math.inf
        self.first = first


class Assembler:
    """Keeps the newest coherent sample set.

    A frame joins the set of its own sample counter; a set is complete when
    every name in `required` has arrived.  Frames of an instant not newer than
    the newest complete set are dropped (counted ``late``), so an older instant
    never mixes with a newer one.  Counters wrap at `modulo`: b is newer than a
    when 0 < (b - a) mod modulo < modulo / 2.  After `resync_after` seconds
    without a complete set any counter is accepted again (a sensor restart).
    """

    def __init__(self, required: Iterable[str], modulo: int = 256, *, resync_after: float = 0.1, max_pending: int = 8):
        self.required = frozenset(required)
        self.modulo = int(modulo)
        self.half = self.modulo // 2
        self.resync_after = resync_after
        self.max_pending = max_pending
        self.pending: dict[int, _Pending] = {}
        self.latest: SampleSet | None = None
        self.completed = 0
        self.late = 0
        self.abandoned = 0
        self.resyncs = 0

    def newer(self, b: int, a: int) -> bool:
        """Serial-number comparison with wrap: is counter b after counter a?"""
        d = (b - a) % self.modulo
        return 0 < d < self.half

    def add(self, frame: FrameLike, arrival: float) -> bool:
        """Add one decoded frame received at monotonic `arrival`; True when it completed a newer set."""
        s = frame.sample
        latest = self.latest
        if latest is not None and not self.newer(s, latest.sample):
            if arrival - latest.completed <= self.resync_after:
                self.late += 1
                return False
            self.resyncs += 1
            self.latest = latest = None
            self.abandoned += len(self.pending)
            self.pending.clear()
        p = self.pending.get(s)
        if p is None:
            if len(self.pending) >= self.max_pending:
                oldest = min(self.pending, key=lambda k: self.pending[k].first)
                del self.pending[oldest]
                self.abandoned += 1
            p = self.pending[s] = _Pending(self.required, arrival)
        values = frame.values
        p.values.update(values)
        p.missing.difference_update(values.keys())
        if frame.timestamp > p.newest_rx:
            p.newest_rx = frame.timestamp
        if p.missing:
            return False
        self.latest = _sample_set(s, p.values, arrival, p.newest_rx)
        self.completed += 1
        # Everything not newer than s is now an older instant: drop it.
        for k in [k for k in self.pending if not self.newer(k, s)]:
            if k != s:
                self.abandoned += 1
            del self.pending[k]
        return True


def required_names(geometry: Geometry, legs: Sequence[int] = ()) -> tuple[str, ...]:
    """Measurement names a coherent set must hold: L1..L6, the passive lengths,
    and the fitted encoders of `legs` (all fitted legs when empty)."""
    names = [f"L{i}" for i in range(1, 7)]
    names += [f"L{7 + j}" for j in range(len(geometry.passive_legs))]
    encoders = geometry.encoders
    for leg in legs or sorted(encoders):
        for e in encoders.get(leg, ()):
            names.append(f"{e}_{leg}")
    return tuple(names)
