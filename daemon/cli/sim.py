"""`hexapose sim`: the plant simulator on any python-can bus.

Example (real kernel path)::

    hexapose sim -i socketcan -c vcan0 --rate 500 --duration 10 --trajectory sine --truth truth.jsonl \\
        --fault drop=0.01 --fault bias=L3:2e-4 --fault from=3 --fault until=6
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hexapose.solvers import Geometry
from hexapose.solvers.noise import NoiseModel

from hexapose.daemon.bus import SocketcanIO, add_bus_arguments, frame_io, open_bus
from hexapose.dbc.codec import Codec
from hexapose.daemon.sim import Faults, Simulator, make_trajectory
from hexapose.replay.output import check_output

from .args import non_negative_float, non_negative_int, positive_float, positive_int


PREPARE_MAX_SAMPLES = 100_000
"""Runs up to this many samples are computed before they start (about 0.3 KB per sample)."""


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("sim", help="simulate the sensor nodes: trajectory -> IK -> sensor model -> DBC frames on a CAN bus")
    add_bus_arguments(p)
    p.add_argument("--geometry", type=Path, metavar="FILE", help="machine geometry TOML (default: shipped general-6-6); its encoders are sent")
    p.add_argument("--dbc", type=Path, metavar="FILE", help="DBC file (default: shipped hexapose.dbc, hexapose_fd.dbc with --fd)")
    p.add_argument("--rate", type=positive_float, default=500.0, metavar="HZ", help="sensor sample rate (default 500)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--duration", type=positive_float, metavar="S", help="seconds to run (default: until Ctrl-C)")
    g.add_argument("--samples", type=non_negative_int, metavar="N", help="samples to send")
    p.add_argument("--trajectory", default="sine", metavar="KIND", help="static, sine, random or csv:FILE (default sine)")
    p.add_argument("--amplitude", type=non_negative_float, default=0.5, metavar="SCALE", help="fraction of the geometry's workspace half-widths (default 0.5)")
    p.add_argument("--frequency", type=positive_float, default=0.25, metavar="HZ", help="base frequency of sine / bandwidth/2 of random (default 0.25)")
    p.add_argument("--seed", type=int, default=0, help="random seed (noise, faults, random trajectory)")
    p.add_argument("--no-noise", action="store_true", help="exact readings (no noise, no quantisation)")
    p.add_argument("--length-sigma", type=non_negative_float, metavar="M", help="length noise, 1 sigma (default: geometry [sensors])")
    p.add_argument("--length-resolution", type=non_negative_float, metavar="M", help="length quantisation step (default: geometry)")
    p.add_argument("--encoder-bits", type=positive_int, metavar="N", help="encoder resolution, bits per turn (default: geometry)")
    p.add_argument("--latency", type=non_negative_float, default=0.0, metavar="MS", help="delay from sampling instant to sending, ms")
    p.add_argument("--jitter", type=non_negative_float, default=0.0, metavar="MS", help="extra per-frame delay, uniform in [0, MS)")
    p.add_argument("--fault", action="append", default=[], metavar="KEY=VALUE",
                   help="inject a fault (repeatable): drop=P, drop_messages=NAME[,..], stuck=L3, bias=L2:1e-4, bad_crc=P, "
                        "wrong_dlc=P, counter_jump=P, unknown_id=P, garbage=BURSTS_PER_S, burst=N, from=S, until=S")
    p.add_argument("--truth", type=Path, metavar="FILE", help="write ground truth (.jsonl or .csv)")
    p.add_argument("--force", action="store_true", help="replace an existing --truth file")
    p.add_argument("--fast", action="store_true", help="do not pace: send as fast as possible (tests)")
    p.set_defaults(func=_do_sim)


def _do_sim(args: argparse.Namespace) -> int:
    if args.truth is not None:
        inputs = [x for x in (args.geometry, args.dbc) if x is not None]
        if args.trajectory.startswith("csv:"):
            inputs.append(Path(args.trajectory[4:]))
        check_output(args.truth, inputs=inputs, force=args.force)  # before the bus is opened
    geometry = Geometry.load(args.geometry) if args.geometry else Geometry.example("general-6-6")
    codec = Codec.from_dbc(args.dbc, fd=args.fd)
    if args.no_noise:
        noise = NoiseModel()
    else:
        over: dict[str, object] = {}
        if args.length_sigma is not None:
            over["length_sigma"] = args.length_sigma
            over["passive_sigma"] = args.length_sigma
        if args.length_resolution is not None:
            over["length_resolution"] = args.length_resolution
        if args.encoder_bits is not None:
            over["encoder_bits"] = args.encoder_bits
        noise = NoiseModel.from_geometry(geometry, **over)
    traj = make_trajectory(args.trajectory, geometry, scale=args.amplitude, frequency=args.frequency, seed=args.seed)
    faults = Faults.parse(args.fault)
    bus = open_bus(args.interface, args.channel, args.bitrate, args.fd, context=args.bus_context)
    try:
        sim = Simulator(geometry, codec, bus, traj, noise, args.rate, faults, args.truth,
                        latency_s=args.latency / 1e3, jitter_s=args.jitter / 1e3, seed=args.seed, realtime=not args.fast)
        n = args.samples if args.samples is not None else (round(args.duration * args.rate) if args.duration else None)
        if not args.fast and n is not None and n <= PREPARE_MAX_SAMPLES:
            # readings (and, without faults, the encoded frames) computed before the first send:
            # while sending, a sample costs one sleep, one clock read and one send
            sim.prepare(samples=n, encode=isinstance(frame_io(bus), SocketcanIO))  # pre-encoded frames: the raw socket path only
        print(f"hexapose sim: {geometry.name}, {len(sim.names)} sensors ({','.join(sim.names)}), {args.rate:g} Hz on "
              f"{getattr(bus, 'channel_info', args.channel)}; Ctrl-C stops", file=sys.stderr)
        try:
            stats = sim.run(args.duration, args.samples)
        except KeyboardInterrupt:
            stats = sim.stats
    finally:
        bus.shutdown()
    print(json.dumps(stats.to_dict()))
    return 0
