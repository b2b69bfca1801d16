"""The demo's ground-truth table: looked up by the pose frame's InputSample bits, bounded in size."""

from hexapose.daemon.cli.demo import TRUTH_DEPTH, Truth


def _pose(k: int) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    return (0.001 * k, 0.0, 0.7), (1.0, 0.0, 0.0, 0.0)


def test_wide_counter_keeps_only_the_newest_samples() -> None:
    t = Truth(bits=16, keep=100)
    for k in range(1000):
        p, q = _pose(k)
        t.remember(k, float(k), p, q)
    assert len(t) == 100  # not one entry per counter value seen
    assert t.at(999, 1e9) == _pose(999)
    assert t.at(900, 1e9) == _pose(900)  # the oldest kept
    assert t.at(899, 1e9) is None  # dropped
    assert t.at(1000, 1e9) is None  # not generated yet


def test_narrow_counter_wraps_and_picks_the_newest_generated_before_the_send() -> None:
    t = Truth(bits=8, keep=1000)  # 256 keys wrap before 1000 samples: nothing is dropped
    for k in range(3 * 256):
        p, q = _pose(k)
        t.remember(k, float(k), p, q)
    assert len(t) == 256
    # key 5 holds counters 5, 261 and 517: the newest generated at or before the send time
    assert t.at(5, 300.0) == _pose(261)
    assert t.at(5, 1e9) == _pose(517)
    assert t.at(5, 4.0) is None
    for k in range(3 * 256, (TRUTH_DEPTH + 3) * 256):
        p, q = _pose(k)
        t.remember(k, float(k), p, q)
    assert t.at(5, 300.0) is None  # older than the TRUTH_DEPTH newest of its key
