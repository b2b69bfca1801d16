"""Re-solve a log offline: raw frames -> coherent sets -> poses, and compare.

1. The /can/rx frames are decoded with the codec built from the log's own DBC
   (:func:`hexapose.replay.batchdecode.decode_frames`, the codec's tables
   applied to whole arrays).
2. Coherent sample sets are rebuilt with the daemon's own
   :class:`hexapose.daemon.loop.Assembler` (same required names, counter
   modulus and resync time as the recording daemon), frames fed in receive
   order with their receive time as arrival time.
3. Every rebuilt set is solved: with ``solve_batch`` when the solvers provide
   it (closed-form methods), else one ``solve`` per set; lengths_only always
   goes one by one, warm-started from the previous valid pose like the daemon.
4. Each set the daemon solved (a /hexapose/sample_set record, then the fresh
   /hexapose/solution record of the same tick) is matched to its rebuilt set
   by sample counter and newest receive time, and the poses are compared.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from hexapose.solvers.errors import HexaposeError

from . import format as fmt
from .batchdecode import Decoded, decode_frames
from .logread import Log

AXES = ("x", "y", "z", "roll", "pitch", "yaw")


@dataclass
class RebuiltSet:
    sample: int
    newest_ns: int
    values: dict[str, float]


@dataclass
class Replayed:
    """Result of :func:`resolve`.

    sets: the rebuilt coherent sets, in completion order.
    solutions: one hexapose Solution per set (same order).
    method, legs, refine: what was used.
    matched: (set index, recorded sample_set record, recorded solution record) of
        each tick the daemon solved that was found among the rebuilt sets.
    unmatched: recorded solves with no rebuilt set (should be 0).
    inputs_identical: every matched set has exactly the recorded values.
    decoded_frames, rejects: decode figures.
    """

    sets: list[RebuiltSet]
    solutions: list[Any]
    method: str
    legs: tuple[int, ...]
    refine: bool
    matched: list[tuple[int, dict[str, Any], dict[str, Any]]] = field(default_factory=list)
    unmatched: int = 0
    inputs_identical: bool = True
    decoded_frames: int = 0
    rejects: dict[tuple[int, str], int] = field(default_factory=dict)
    recorded_method: str | None = None

    def differences(self) -> dict[str, Any]:
        """Largest |replayed - recorded| per axis (m; rad for roll/pitch/yaw), the largest
        rotation angle between the two (rad), and status agreement, over matched ticks
        where both have a pose."""
        from hexapose.solvers import Pose

        worst = dict.fromkeys(AXES, 0.0)
        worst_angle = 0.0
        both = same_status = 0
        status_diff = 0
        for i, _ss, rec in self.matched:
            sol = self.solutions[i]
            recorded = (rec.get("solution") or {}).get("pose")
            rstat = (rec.get("solution") or {}).get("status", rec.get("status"))
            if sol.status.value == rstat:
                same_status += 1
            else:
                status_diff += 1
            if recorded is None or sol.pose is None:
                continue
            both += 1
            rp = Pose.from_dict(recorded)
            for k, a, b in zip(AXES[:3], sol.pose.position, rp.position):
                worst[k] = max(worst[k], abs(float(a) - float(b)))
            for k, a, b in zip(AXES[3:], sol.pose.rpy(), rp.rpy()):
                d = abs(math.remainder(a - b, 2 * math.pi))
                worst[k] = max(worst[k], d)
            worst_angle = max(worst_angle, sol.pose.distance(rp)[1])
        return {"per_axis": worst, "angle": worst_angle, "compared": both, "same_status": same_status, "status_differs": status_diff}


def _config_solver(log: Log) -> dict[str, Any]:
    return dict(log.config.get("solver", {}))


def rebuild_sets(log: Log, codec: Any, required: Sequence[str], progress: Callable[[int, int], None] | None = None) -> tuple[list[RebuiltSet], Decoded]:
    """Decode /can/rx and run the daemon's assembler over it."""
    frames = log.frames(fmt.TOPIC_RX, progress=progress)
    dec = decode_frames(codec, frames)
    rate = float(log.config.get("loop", {}).get("rate_hz", 0) or 0)
    try:
        from hexapose.daemon.loop import Assembler
    except ImportError:  # pragma: no cover - the daemon package is part of hexapose
        from ._assembler import Assembler  # type: ignore[no-redef]
    resync = max(0.1, 20.0 / rate) if rate > 0 else 0.1
    asm = Assembler(required, codec.sample_modulus, resync_after=resync)
    names_of = {fid: [f.name for f in lay.measurements] for fid, lay in codec._inputs.items()}  # noqa: SLF001
    cols = {k: v.tolist() for k, v in dec.values.items()}
    ids = dec.id.tolist()
    samples = dec.sample.tolist()
    times = dec.t_ns.tolist()
    out: list[RebuiltSet] = []
    frame = _Frame()
    add = asm.add
    isnan = math.isnan
    for k in range(len(ids)):
        vals = {}
        for name in names_of[ids[k]]:
            v = cols[name][k]
            if not isnan(v):
                vals[name] = v
        t = times[k]
        frame.sample = samples[k]
        frame.timestamp = t / 1e9
        frame.arbitration_id = ids[k]
        frame.values = vals
        frame.t_ns = t
        if add(frame, t / 1e9):
            latest = asm.latest
            out.append(RebuiltSet(latest.sample, _newest_ns(latest, times, k), dict(latest.values)))
    return out, dec


def _newest_ns(latest: Any, times: list[int], k: int) -> int:
    return int(round(latest.newest_rx * 1e9))


class _Frame:
    """The few attributes the assembler reads (a SensorFrame without the allocation per frame)."""

    __slots__ = ("sample", "timestamp", "arbitration_id", "values", "t_ns")


def required_names(geometry: Any, legs: Sequence[int]) -> tuple[str, ...]:
    try:
        from hexapose.daemon.loop import required_names as daemon_required

        return tuple(daemon_required(geometry, legs))
    except ImportError:  # pragma: no cover
        names = [f"L{i}" for i in range(1, 7)] + [f"L{7 + j}" for j in range(len(geometry.passive_legs))]
        for leg in legs or sorted(geometry.encoders):
            names += [f"{e}_{leg}" for e in geometry.encoders.get(leg, ())]
        return tuple(names)


def measurement_of(geometry: Any, legs: Sequence[int], values: dict[str, float]) -> Any:
    """The solver's Measurement from a set's values (as the daemon builds it)."""
    from hexapose.solvers import Measurement

    encoders = geometry.encoders
    angles = {}
    for leg in legs or sorted(encoders):
        fitted = encoders.get(leg, ())
        if "t1" in fitted:
            angles[leg] = (values[f"t1_{leg}"], values[f"t2_{leg}"] if "t2" in fitted else None)
    return Measurement(
        tuple(values[f"L{i}"] for i in range(1, 7)),
        angles,
        tuple(values[f"L{7 + j}"] for j in range(len(geometry.passive_legs))),
    )


def solve_sets(geometry: Any, sets: list[RebuiltSet], method: str, legs: Sequence[int], refine: bool) -> list[Any]:
    """One Solution per set (batch solver when available and the method allows)."""
    from hexapose import solvers

    batch = getattr(solvers, "solve_batch", None)
    if batch is not None and method != "lengths_only" and sets:
        try:
            return _solve_batch(batch, geometry, sets, method, legs, refine)
        except NotImplementedError:
            pass
    out = []
    prior = None
    leg_arg = list(legs) or None
    for s in sets:
        try:
            m = measurement_of(geometry, legs, s.values)
        except (KeyError, ValueError):
            out.append(None)
            continue
        sol = solvers.solve(geometry, m, method, prior=prior, refine=refine, legs=leg_arg)
        if sol.valid:
            prior = sol.pose
        out.append(sol)
    return out


def _solve_batch(batch: Any, geometry: Any, sets: list[RebuiltSet], method: str, legs: Sequence[int], refine: bool) -> list[Any]:
    n = len(sets)
    L = np.array([[s.values.get(f"L{i}", np.nan) for i in range(1, 7)] for s in sets])
    t1 = np.full((n, 6), np.nan)
    t2 = np.full((n, 6), np.nan)
    use = legs or sorted(geometry.encoders)
    for leg in use:
        fitted = geometry.encoders.get(leg, ())
        if "t1" in fitted:
            t1[:, leg - 1] = [s.values.get(f"t1_{leg}", np.nan) for s in sets]
        if "t2" in fitted:
            t2[:, leg - 1] = [s.values.get(f"t2_{leg}", np.nan) for s in sets]
    k = len(geometry.passive_legs)
    P = np.array([[s.values.get(f"L{7 + j}", np.nan) for j in range(k)] for s in sets]).reshape(n, k)
    res = batch(geometry, L, t1, t2, P, method=method, refine=refine, legs=list(legs) or None)
    if hasattr(res, "solutions"):
        sols = res.solutions() if callable(res.solutions) else res.solutions
        return list(sols)
    if hasattr(res, "__getitem__") and hasattr(res, "__len__"):
        return [res[i] for i in range(len(res))]
    raise NotImplementedError("unknown BatchSolution shape")


def resolve(
    log: Log,
    *,
    method: str | None = None,
    geometry: Any = None,
    progress: Callable[[int, int], None] | None = None,
) -> Replayed:
    """Re-solve a log (see the module docstring).  method/geometry None = as recorded."""
    cfg = _config_solver(log)
    recorded_method = cfg.get("method") or log.info.get("method")
    if isinstance(recorded_method, str) and recorded_method.startswith('"'):
        recorded_method = recorded_method.strip('"')
    use_method = method or recorded_method or "auto"
    legs = tuple(int(x) for x in (cfg.get("legs") or ()))
    refine = bool(cfg.get("refine", True))
    g = geometry if geometry is not None else log.geometry()
    codec = log.codec()
    sets, dec = rebuild_sets(log, codec, required_names(g, legs), progress=progress)
    sols = solve_sets(g, sets, use_method, legs, refine)
    rep = Replayed(sets, sols, use_method, legs, refine, decoded_frames=len(dec.index), rejects=dec.rejects, recorded_method=recorded_method)
    _match(log, rep)
    return rep


def _match(log: Log, rep: Replayed) -> None:
    by_key: dict[tuple[int, int], int] = {}
    for i, s in enumerate(rep.sets):
        by_key[(s.sample, s.newest_ns)] = i
    sample_sets = log.json_messages(fmt.TOPIC_SAMPLE_SET)
    fresh = [r for _, r in log.json_messages(fmt.TOPIC_SOLUTION) if r.get("fresh", True) and r.get("solution") is not None]
    # the daemon records a sample set and the fresh solution of the same tick, in that order
    for (t, ss), sol in zip(sample_sets, fresh):
        if sol.get("sample") is not None and sol.get("sample") != ss.get("sample"):
            rep.unmatched += 1
            continue
        i = None
        for dt in (0, -1, 1, -2, 2, -3, 3):
            i = by_key.get((int(ss["sample"]), int(t) + dt))
            if i is not None:
                break
        if i is None:
            rep.unmatched += 1
            continue
        if dict(ss.get("values", {})) != rep.sets[i].values:
            rep.inputs_identical = False
        rep.matched.append((i, ss, sol))
    if len(fresh) != len(sample_sets):
        rep.unmatched += abs(len(fresh) - len(sample_sets))


def check_method(method: str | None) -> None:
    known = {"auto", "six_angles", "four_angles", "three_angles", "passive_legs", "lengths_only"}
    if method is not None and method not in known:
        raise HexaposeError(f"unknown method {method!r}; one of {', '.join(sorted(known))}")
