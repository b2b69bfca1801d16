"""Minimal coherent-set assembler, used only when hexapose.daemon.loop is not installed.

The daemon's :class:`hexapose.daemon.loop.Assembler` is the reference; this one
keeps its interface (``add(frame, arrival) -> bool``, ``latest``) and its main
rule: a set completes when every required name of one sample counter has
arrived, and an instant not newer than the newest complete one is dropped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping


@dataclass(frozen=True)
class _Set:
    sample: int
    values: Mapping[str, float]
    completed: float
    newest_rx: float


class Assembler:
    def __init__(self, required: Iterable[str], modulo: int = 256, *, resync_after: float = 0.1, max_pending: int = 8):
        self.required = frozenset(required)
        self.modulo = modulo
        self.resync_after = resync_after
        self.max_pending = max_pending
        self.pending: dict[int, tuple[dict[str, float], float, float]] = {}
        self.latest: _Set | None = None

    def _newer(self, b: int, a: int) -> bool:
        d = (b - a) % self.modulo
        return 0 < d < self.modulo // 2

    def add(self, frame: Any, arrival: float) -> bool:
        s = frame.sample
        if self.latest is not None and not self._newer(s, self.latest.sample):
            if arrival - self.latest.completed <= self.resync_after:
                return False
            self.latest = None
            self.pending.clear()
        values, newest, first = self.pending.get(s, ({}, -math.inf, arrival))
        if s not in self.pending and len(self.pending) >= self.max_pending:
            del self.pending[min(self.pending, key=lambda k: self.pending[k][2])]
        values.update(frame.values)
        newest = max(newest, frame.timestamp)
        self.pending[s] = (values, newest, first)
        if not self.required <= values.keys():
            return False
        self.latest = _Set(s, values, arrival, newest)
        for k in [k for k in self.pending if not self._newer(k, s)]:
            del self.pending[k]
        return True
