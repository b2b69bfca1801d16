"""The loop's garbage collection: after a tick, in its slack (hexapose.daemon.garbage)."""

from __future__ import annotations

import gc
import weakref
from typing import Any

import can

from daemon_support import channel_name, make_config
from hexapose.daemon.garbage import FORCE_FACTOR, MIN_SLACK, GcPolicy

T = 0.001
P = GcPolicy((700, 10, 10), T)


def test_nothing_is_due_below_generation_0s_threshold() -> None:
    assert P.due((700, 0, 0), 1.0) is None
    assert P.due((701, 0, 0), 1.0) == (0, False)


def test_a_collection_waits_for_a_tick_that_leaves_slack() -> None:
    assert P.due((701, 0, 0), 0.9 * MIN_SLACK * T) is None
    assert P.due((701, 0, 0), MIN_SLACK * T) == (0, False)
    assert P.due((701, 0, 0), -0.5 * T) is None  # a tick that ended past its slot


def test_too_much_pending_is_collected_without_slack() -> None:
    assert P.due((FORCE_FACTOR * 700 - 1, 0, 0), 0.0) is None
    assert P.due((FORCE_FACTOR * 700, 0, 0), 0.0) == (0, True)
    assert P.due((FORCE_FACTOR * 700, 0, 0), -1.0) == (0, True)


def test_the_generation_is_the_oldest_over_its_threshold_as_cpython() -> None:
    assert P.due((701, 10, 0), 1.0) == (0, False)
    assert P.due((701, 11, 0), 1.0) == (1, False)
    assert P.due((701, 11, 11), 1.0) == (2, False)
    assert P.due((701, 3, 11), 1.0) == (2, False)


def test_collection_off_stays_off() -> None:
    assert GcPolicy((0, 10, 10), T).due((10**6, 50, 50), 1.0) is None


class _Cycle:
    def __init__(self) -> None:
        self.me = self


def test_the_loop_collects_in_the_slack_and_gives_automatic_collection_back() -> None:
    """While the loop runs, automatic collection is off; cyclic garbage made in the ticks is
    still collected (by the loop, after the ticks), and collection is on again afterwards."""
    from hexapose.daemon.run import Daemon

    assert gc.isenabled()
    cfg = make_config(channel_name())
    seen: list[bool] = []
    refs: list[weakref.ref[_Cycle]] = []
    junk: list[Any] = []

    def tick(out: Any, t: float) -> None:
        seen.append(gc.isenabled())
        for _ in range(300):  # cyclic garbage: only the collector frees it
            refs.append(weakref.ref(_Cycle()))
            junk.append([[], [], []])
        junk.clear()

    d = Daemon(cfg, bus_factory=lambda: can.Bus(interface="virtual", channel=cfg.bus.channel), recorder=None, on_tick=tick)
    d.run(duration=1.0, install_signals=False)
    assert gc.isenabled()
    assert len(seen) > 20 and not any(seen)
    g = d.diagnostics()["gc"]
    assert g["passes"][0] > 0 and sum(g["passes"]) == sum(d.gc_passes)
    assert not g["in_slack"]  # the loop has ended
    made = len(refs)
    alive = sum(r() is not None for r in refs)
    assert alive < 0.2 * made, (alive, made)  # what is left: the ticks since the last pass
