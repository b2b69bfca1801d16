"""When the loop runs the cyclic garbage collector: after a tick, in its slack.  Pure code.

CPython collects generation 0 whenever 700 more container objects were allocated than
freed, wherever that allocation happens: inside a tick on the loop thread, or on any
thread holding the interpreter lock while the loop waits for it.  A generation-0 pass
costs 0.1-0.2 ms here and a generation-1 pass (every 11th) 0.25 ms or, with many young
objects, over 1 ms: at 1 kHz, a tick that takes one can run past its slot.

So while the loop runs, automatic collection is off (``gc.disable``) and the loop calls
:meth:`GcPolicy.due` after each tick with the collector's counts and the tick's slack.  It
answers with the generation CPython itself would collect at these counts (its own
thresholds, ``gc.get_threshold()``), but only when the slack is at least
:attr:`GcPolicy.min_slack` of the period; once :data:`FORCE_FACTOR` x the threshold is
pending it collects anyway, slack or not (an overloaded loop never grows memory without
bound).  Objects built before the loop are frozen out of the collector's sight
(``gc.freeze``), so these passes only walk what the loop made.
"""

from __future__ import annotations

from dataclasses import dataclass

FORCE_FACTOR = 8
"""A collection is due regardless of slack once this many times generation 0's threshold is pending."""
MIN_SLACK = 0.4
"""Fraction of the period a tick must leave before its slot's end for a collection to run after it."""


@dataclass(frozen=True)
class GcPolicy:
    """thresholds: ``gc.get_threshold()`` when the loop started (generation 0's is container
    allocations minus frees; 1's and 2's are passes of the generation below).  A zero
    generation-0 threshold means collection was off: :meth:`due` never collects."""

    thresholds: tuple[int, int, int]
    period: float
    min_slack: float = MIN_SLACK
    force_factor: int = FORCE_FACTOR

    def due(self, counts: tuple[int, int, int], slack: float) -> tuple[int, bool] | None:
        """(generation, forced) to collect now, or None.

        counts: ``gc.get_count()``; slack: seconds left until the slot's end after the tick."""
        t0, t1, t2 = self.thresholds
        c0, c1, c2 = counts
        if t0 <= 0 or c0 <= t0:
            return None
        forced = c0 >= self.force_factor * t0
        if not forced and slack < self.min_slack * self.period:
            return None
        # as CPython's collect_generations: the oldest generation over its threshold (a pass
        # of generation g counts one for g + 1); without its rule that a full pass waits for
        # the long-lived objects to have grown by 25 %: after gc.freeze there are few
        gen = 2 if c2 > t2 else 1 if c1 > t1 else 0
        return gen, forced
