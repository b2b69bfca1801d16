"""`hexapose run [--config FILE]`: the daemon (foreground; systemd Type=notify).

``run --check`` validates everything `run` would need before it touches the
bus: the configuration, the geometry, the DBC (loaded and compiled for the
configured profile, and carrying every measurement the geometry and the
solver need), and, for socketcan, that the CAN interface exists.  It prints
the effective configuration as JSON, or one ``error:`` line and exits 1.
"""

from __future__ import annotations

import argparse
import logging
import socket
import sys
from typing import Any

from hexapose.solvers.errors import ConfigError

from hexapose.daemon.config import DEFAULT_CONFIG, DaemonConfig, load_config

from .args import positive_float

ARPHRD_CAN = 280
"""/sys/class/net/<if>/type of a CAN interface (linux/if_arp.h)."""


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("run", help="run the pose daemon (foreground; SIGTERM stops, SIGHUP rotates the recording)")
    p.add_argument("--config", "-c", default=DEFAULT_CONFIG, metavar="FILE", help=f"daemon configuration TOML (default {DEFAULT_CONFIG})")
    p.add_argument("--check", action="store_true", help="validate the configuration, the DBC and the CAN interface, print the effective configuration as JSON and exit")
    p.add_argument("--duration", type=positive_float, metavar="S", help="stop after S seconds (tests, demos)")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="log level on stderr (default INFO)")
    p.set_defaults(func=_do_run)


def check_codec(config: DaemonConfig) -> Any:
    """The Codec `run` would use; ConfigError when the DBC cannot serve this machine."""
    from hexapose.dbc.assembly import required_names
    from hexapose.dbc.codec import Codec

    codec = Codec.from_dbc(config.bus.dbc, fd=config.bus.fd)  # ConfigError naming the DBC file and message
    g = config.geometry.geometry
    missing = [n for n in required_names(g, config.solver.legs) if n not in codec.measurement_message]
    if missing:
        raise ConfigError(
            f"the DBC {codec.source} carries no {', '.join(missing)}, which geometry {g.name} needs "
            "(a DBC for another machine or profile?)",
            file=config.source,
            key="bus.dbc",
        )
    return codec


def check_interface(config: DaemonConfig) -> None:
    """ConfigError when the bus is socketcan and its channel is not an existing CAN network interface."""
    cfg = config.bus.python_can_config()
    if cfg.get("interface") != "socketcan":
        return  # other python-can interfaces have no kernel name to look up
    channel = cfg.get("channel")
    if not channel:
        raise ConfigError("socketcan needs a channel (can0, vcan0, ...)", file=config.source, key="bus.channel")
    try:
        socket.if_nametoindex(str(channel))
    except OSError:
        raise ConfigError(f"CAN interface {channel!r} does not exist on this machine (ip link show)", file=config.source, key="bus.channel") from None
    try:
        with open(f"/sys/class/net/{channel}/type", encoding="ascii") as f:
            kind = int(f.read().strip())
    except (OSError, ValueError):
        return  # no sysfs (a container): existence is all that can be checked
    if kind != ARPHRD_CAN:
        raise ConfigError(f"network interface {channel!r} is not a CAN interface (type {kind})", file=config.source, key="bus.channel")


def _do_run(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    # run checks its DBC as --check does: a DBC for another machine or profile is one error line
    # and exit 1 before the bus opens, not a daemon that runs and never completes a set.
    codec = check_codec(config)
    if args.check:
        import json

        from hexapose.daemon.loop import DaemonState

        DaemonState.from_config(config, modulo=int(codec.sample_modulus))  # what the daemon builds from it
        check_interface(config)
        print(json.dumps(config.to_dict(), indent=2))
        return 0
    logging.basicConfig(level=args.log_level, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    import faulthandler

    faulthandler.enable()  # a watchdog SIGABRT (or a crash) leaves every thread's traceback on stderr
    from hexapose.daemon.run import Daemon

    daemon = Daemon(config, codec=codec)
    daemon.run(duration=args.duration)
    logging.getLogger("hexapose.daemon").info("stopped (%s): %s", daemon.stop_reason or "end", daemon.one_line())
    return 0
