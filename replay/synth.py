"""Synthetic recordings: what the daemon would write, without a bus or a daemon.

For tests and benchmarks.  A smooth trajectory of the geometry's workspace is
turned into sensor readings (inverse kinematics + the shared noise model),
encoded into input frames with the codec, and each sample is then handled the
way the daemon does: frames decoded, the coherent set assembled, solved, and
the frames, the set and the tick's decision handed to a
:class:`~hexapose.replay.recorder.Recorder` in the daemon's record shapes.
Timestamps are synthetic (start + k / rate), so a log of minutes is written in
seconds.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from hexapose.dbc.assembly import Assembler, required_names
from hexapose.solvers import Geometry, Pose
from hexapose.solvers.ik import inverse_kinematics_batch
from hexapose.solvers.noise import NoiseModel, apply_noise_batch
from hexapose.solvers.sensors import to_readings

from .format import FramePacker


@dataclass
class Sample:
    """One sampling instant: its counter, input frames (can.Message) and the true pose."""

    sample: int
    t: float
    frames: list[Any]
    truth: Pose


def trajectory(geometry: Geometry, n: int, rate: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) positions and (n, 4) quaternions: per-axis sinusoids inside the workspace."""
    from hexapose.solvers.rotation import matrix_to_quat, rpy_to_matrix

    t = np.arange(n) / rate
    rng = np.random.default_rng(seed)
    f = rng.uniform(0.2, 1.0, 6)
    ph = rng.uniform(0, 2 * np.pi, 6)
    ws = geometry.workspace
    amp_p = 0.5 * np.array(ws.position)
    amp_r = 0.5 * np.array(ws.orientation)
    pos = geometry.home_position[None, :] + amp_p[None, :] * np.sin(2 * np.pi * f[:3] * t[:, None] + ph[:3])
    rpy = amp_r[None, :] * np.sin(2 * np.pi * f[3:] * t[:, None] + ph[3:])
    quats = np.array([matrix_to_quat(rpy_to_matrix(*r)) for r in rpy])
    return pos, quats


def samples(
    geometry: Geometry, codec: Any, n: int, rate: float, *, t0: float = 1.7e9, seed: int = 0, noise: bool = True,
    bias: Mapping[str, float] | None = None, bias_after_s: float = 0.0,
) -> Iterator[Sample]:
    """n sampling instants at `rate` Hz starting at wall-clock `t0` (s): encoded input frames.

    Frames of one instant are 20 us apart (a sensor node's burst).  bias: offsets added to
    readings (name -> m or rad, e.g. {"L3": 0.005}) from `bias_after_s` s on: a faulty
    sensor, whose solves come out inconsistent with that sensor named worst."""
    pos, quats = trajectory(geometry, n, rate, seed)
    readings = to_readings(geometry, inverse_kinematics_batch(geometry, pos, quats))
    if noise:
        readings = apply_noise_batch(readings, NoiseModel.from_geometry(geometry), np.random.default_rng(seed + 1))
    encoders = geometry.encoders
    names_t = [(leg, e) for leg in sorted(encoders) for e in encoders[leg]]
    for k in range(n):
        values = {f"L{i + 1}": float(readings["lengths"][k, i]) for i in range(6)}
        for j in range(readings["passive"].shape[1]):
            values[f"L{7 + j}"] = float(readings["passive"][k, j])
        for leg, e in names_t:
            values[f"{e}_{leg}"] = float(readings[e][k, leg - 1])
        if bias and k / rate >= bias_after_s:
            for key, off in bias.items():
                values[key] += off
        t = t0 + k / rate
        msgs = codec.encode_inputs(k % codec.sample_modulus, values, timestamp=t)
        for j, m in enumerate(msgs):
            m.timestamp = t + 20e-6 * j
        yield Sample(k % codec.sample_modulus, t, msgs, Pose(pos[k], quats[k]))


class DaemonLike:
    """The daemon's per-tick recording path, for a synthetic log (one tick per sample).

    Uses the daemon's Assembler and required names, the solver's
    ``solve`` with the configured method, and records exactly the daemon's
    record shapes (sample_set at the set's newest receive time, then the tick's
    solution record with ``fresh`` and the solver's ``to_dict()``).
    """

    def __init__(self, geometry: Geometry, codec: Any, recorder: Any, *, method: str = "auto", legs: tuple[int, ...] = (), refine: bool = True, rate: float = 500.0, outputs: bool = True):
        self.geometry, self.codec, self.recorder = geometry, codec, recorder
        self.method, self.legs, self.refine, self.rate = method, legs, refine, rate
        self.assembler = Assembler(required_names(geometry, legs), codec.sample_modulus, resync_after=max(0.1, 20.0 / rate))
        self.tick = 0
        self.prior: Pose | None = None
        self.solved = 0
        self.outputs = outputs
        self._rx, self._tx = FramePacker(), FramePacker()

    def config(self) -> dict[str, Any]:
        """The configuration the recorder should attach (the keys replay reads)."""
        return {
            "solver": {"method": self.method, "legs": list(self.legs), "refine": self.refine},
            "loop": {"rate_hz": self.rate},
            "geometry": {"name": self.geometry.name},
        }

    def feed(self, s: Sample) -> dict[str, Any] | None:
        """Record the sample's frames, then run one tick; returns the solution record."""
        from hexapose.solvers import solve

        from .resolve import measurement_of

        rec = self.recorder
        fresh = False
        rx = self._rx
        for m in s.frames:
            rx.add_message(m)
            f = self.codec.decode(m)
            if f is not None and self.assembler.add(f, m.timestamp):
                fresh = True
        rec.frames_in(rx.take())  # one record per tick, as the daemon does
        self.tick += 1
        t_send = s.frames[-1].timestamp + 100e-6
        latest = self.assembler.latest
        if not fresh or latest is None:
            record: dict[str, Any] = {"tick": self.tick, "sample": None, "status": "no_data", "status_code": 6, "valid": False, "fresh": False, "pose": None}
            self._send(None, record, t_send)
            rec.solution(int(t_send * 1e9), record)
            return record
        sol = solve(self.geometry, measurement_of(self.geometry, self.legs, dict(latest.values)), self.method, prior=self.prior, refine=self.refine, legs=list(self.legs) or None)
        self.solved += 1
        if sol.valid:
            self.prior = sol.pose
        rec.sample_set(int(latest.newest_rx * 1e9), latest.sample, latest.values)
        record = {
            "tick": self.tick,
            "sample": latest.sample,
            "status": sol.status.value,
            "status_code": {"unique": 0, "ambiguous": 1, "degenerate": 2, "inconsistent": 3, "no_solution": 4}[sol.status.value],
            "valid": sol.valid,
            "continuity": False,
            "fresh": True,
            "pose": sol.pose.to_dict() if sol.valid and sol.pose is not None else None,
            "solve_time_s": 0.0,
            "latency_s": t_send - latest.newest_rx,
            "age_s": 0.0,
            "solution": sol.to_dict(),
        }
        self._send(sol, record, t_send)
        rec.solution(int(t_send * 1e9), record)
        return record

    def _send(self, sol: Any, record: dict[str, Any], t_send: float) -> None:
        """The tick's output frames (the daemon's encode_outputs), recorded as sent at `t_send` (s)."""
        if not self.outputs:
            return
        frames = self.codec.encode_outputs(
            sol.pose if sol is not None and record["valid"] else None, valid=bool(record["valid"]), status=record["status"],
            method=(sol.method if sol is not None else None), input_sample=record["sample"] or 0, timestamp=t_send,
        )
        tx = self._tx
        t_ns = int(t_send * 1e9)
        for j, m in enumerate(frames):  # sent 1 us apart, the last one just before the tick's time
            tx.add_message(m, t_ns - 1000 * (len(frames) - j))
        self.recorder.frames_out(tx.take())


def make_log(
    directory: str | Path,
    *,
    seconds: float = 2.0,
    rate: float = 500.0,
    geometry: str = "general-6-6",
    method: str = "auto",
    seed: int = 0,
    fd: bool = False,
    solve_every: bool = True,
    bias: Mapping[str, float] | None = None,
    bias_after_s: float = 0.0,
    **recorder_kw: Any,
) -> tuple[Path, DaemonLike, list[Sample]]:
    """Write one synthetic log into `directory`; returns (file, the daemon stand-in, the samples).
    bias, bias_after_s: a faulty sensor (see :func:`samples`)."""
    from hexapose.dbc.codec import Codec
    from hexapose.solvers import example_path

    from .recorder import Recorder

    g = Geometry.example(geometry)
    codec = Codec.from_dbc(fd=fd)
    n = int(round(seconds * rate))
    stand = DaemonLike(g, codec, None, method=method, rate=rate)
    recorder_kw.setdefault("fsync", False)
    rec = Recorder(directory, geometry=example_path(geometry), config=stand.config(), metadata={"method": method, "geometry_name": g.name, **recorder_kw.pop("metadata", {})}, fd=fd, queue_size=10**7, **recorder_kw)
    stand.recorder = rec
    rec.start()
    out = []
    try:
        for k, s in enumerate(samples(g, codec, n, rate, seed=seed, bias=bias, bias_after_s=bias_after_s)):
            stand.feed(s)
            out.append(s)
            if not k & 255:
                while rec.backlog() > 50_000 and rec.state()["state"] == "recording":  # back-pressure: memory stays flat
                    time.sleep(0.005)
    finally:
        rec.close()  # waits while the writer works: a long log is finished, however long that takes
    return Path(rec.files[-1]), stand, out


def _pose_error(a: Pose, b: Pose) -> tuple[float, float]:
    dp, ang = a.distance(b)
    return dp, ang if math.isfinite(ang) else math.inf
