"""The one `hexapose` command.

Each subcommand is a module, in the package that owns the work, with
``add_subparser(subparsers)`` that registers its parser and sets
``func=_do_<cmd>``.  A module that fails to import becomes an error stub so the
other commands still work (cantools' pattern).

Error policy: every expected failure (a HexaposeError, a file that cannot be
read, text that is not UTF-8, a closed output pipe) and every usage error ends
as one line ``error: <message>`` on stderr and exit code 1 (see
:mod:`hexapose.daemon.cli.exitcodes`); ``--debug`` shows the traceback instead.
Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from hexapose.solvers.errors import HexaposeError

from .exitcodes import EXIT_ERROR, EXIT_INTERRUPTED

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing: `hexapose status` is kept light
if TYPE_CHECKING:
    from typing import Any, NoReturn, Sequence

# (module, command name).  Add one line per subcommand; keep the list sorted by command.
COMMANDS: list[tuple[str, str]] = [
    ("hexapose.daemon.cli.accuracy", "accuracy"),
    ("hexapose.daemon.cli.bench", "bench"),
    ("hexapose.daemon.cli.calibrate", "calibrate"),
    ("hexapose.daemon.cli.dbc", "dbc"),
    ("hexapose.daemon.cli.demo", "demo"),
    ("hexapose.daemon.cli.docs", "docs"),
    ("hexapose.daemon.cli.fleet", "fleet"),
    ("hexapose.daemon.cli.live", "live"),
    ("hexapose.daemon.cli.run", "run"),
    ("hexapose.daemon.cli.replay", "replay"),
    ("hexapose.daemon.cli.sim", "sim"),
    ("hexapose.daemon.cli.solve", "solve"),
    ("hexapose.daemon.cli.status", "status"),
]


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("hexapose")
    except PackageNotFoundError:  # pragma: no cover - not installed
        return "unknown"


class _Version(argparse.Action):
    """--version, looked up only when asked for (importlib.metadata costs 0.1 s at start-up)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any, option_string: str | None = None) -> None:
        print(f"hexapose {_version()}")
        parser.exit()


class Parser(argparse.ArgumentParser):
    """argparse with hexapose's usage errors: one line ``error: ...`` and exit code 1.

    argparse exits 2 on a usage error, which `hexapose status` uses for "pose
    invalid"; every subcommand parser is of this class (add_subparsers uses
    the parent's class)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_ERROR, f"error: {self.prog}: {message} (see {self.prog} --help)\n")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole parser; with `only` (a command name), only that command's module is
    imported, so a light command (``hexapose status``) pays for nothing else."""
    parser = Parser(prog="hexapose", description="Closed-form pose daemon for Gough-Stewart hexapods.")
    parser.add_argument("--version", action=_Version, nargs=0, help="show the version and exit")
    parser.add_argument("--debug", action="store_true", help="show the full traceback on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module_name, command in COMMANDS:
        if only is not None and command != only:
            continue
        try:
            module = importlib.import_module(module_name)
            module.add_subparser(sub)
        except ImportError as exc:  # a command whose dependencies are missing becomes a stub; the rest work
            stub = sub.add_parser(command, help=f"(unavailable: {exc})")
            stub.set_defaults(func=_broken(command, exc))
    return parser


def _command_of(argv: Sequence[str]) -> str | None:
    """The subcommand named in `argv` (the first word that is not an option), if it is one."""
    names = {c for _, c in COMMANDS}
    for word in argv:
        if not word.startswith("-"):
            return word if word in names else None
    return None


def _broken(command: str, exc: Exception):  # type: ignore[no-untyped-def]
    def run(args: argparse.Namespace) -> int:
        raise HexaposeError(f"command '{command}' is unavailable: {type(exc).__name__}: {exc}")

    return run


def error_message(exc: BaseException) -> str | None:
    """The one-line message of an expected failure, or None for anything else (a bug)."""
    if isinstance(exc, BrokenPipeError):
        return "output closed before the command finished (broken pipe)"
    if isinstance(exc, HexaposeError):
        return str(exc)
    if isinstance(exc, UnicodeDecodeError):
        return f"input is not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset {exc.start}); a binary file?"
    if isinstance(exc, OSError):
        where = f"{exc.filename}: " if exc.filename is not None else ""
        return f"{where}{exc.strerror or exc}"
    return None


def _quiet_stdout() -> None:
    """After a broken pipe: point stdout at /dev/null so that the interpreter's final flush does not fail again."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # not a real file (tests capture stdout)
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    os.close(devnull)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; returns its exit code (see hexapose.daemon.cli.exitcodes)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(_command_of(argv))
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version (0) and usage errors (1): a code, not an exception
        return exc.code if isinstance(exc.code, int) else EXIT_ERROR
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, inside the error policy, not at interpreter exit
        return code
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except (HexaposeError, OSError, UnicodeDecodeError) as exc:
        if args.debug:
            raise
        if isinstance(exc, BrokenPipeError):
            _quiet_stdout()
        try:
            print(f"error: {error_message(exc)}", file=sys.stderr)
        except OSError:  # stderr closed too: nothing left to tell
            pass
        return EXIT_ERROR


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
