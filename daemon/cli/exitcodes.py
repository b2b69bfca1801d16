"""The exit codes of every ``hexapose`` command: one table, the single source of truth.

``docs/exit-codes.md`` is generated from :data:`TABLE` (``python -m
hexapose.daemon.cli.exitcodes > docs/exit-codes.md``); a test checks that the
two agree.  A code means one thing in every command: a usage error is 1 like
every other expected failure, never a code a command uses for a result.
"""

from __future__ import annotations

from collections import namedtuple

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_STATUS_INVALID = 2
EXIT_STATUS_NOT_RUNNING = 3
EXIT_STATUS_BAD_REPLY = 4
EXIT_OVER_BUDGET = 5
EXIT_INTERRUPTED = 130


# A collections.namedtuple, not typing.NamedTuple: `hexapose status` imports this table and
# should not pay for importing typing.
ExitCode = namedtuple("ExitCode", ["code", "name", "commands", "meaning"])
"""One exit code: its number, constant name, the commands that use it, what it means."""


TABLE: tuple[ExitCode, ...] = (
    ExitCode(EXIT_OK, "EXIT_OK", "every command", "done; for `status`: the daemon runs and its pose is valid"),
    ExitCode(
        EXIT_ERROR,
        "EXIT_ERROR",
        "every command",
        "an expected failure, reported as one line `error: ...` on stderr: a usage error (unknown flag, bad number such as "
        "NaN, inf, zero or a negative value where it has no meaning), a missing, unreadable or malformed input file "
        "(directory, binary, not UTF-8, not TOML/JSON/DBC/MCAP), an output that would overwrite an input or an existing "
        "file without `--force`, a missing output directory, a closed output pipe, a configuration `run --check` rejects",
    ),
    ExitCode(EXIT_STATUS_INVALID, "EXIT_STATUS_INVALID", "`status`", "the daemon runs but its pose is not valid (stale, no data, inconsistent, ...)"),
    ExitCode(EXIT_STATUS_NOT_RUNNING, "EXIT_STATUS_NOT_RUNNING", "`status`", "no daemon answers on the status socket (not running, or no permission)"),
    ExitCode(EXIT_STATUS_BAD_REPLY, "EXIT_STATUS_BAD_REPLY", "`status`", "something answered on the socket, but not with a status document"),
    ExitCode(EXIT_OVER_BUDGET, "EXIT_OVER_BUDGET", "`dbc load`", "the table was printed and the total bus load is over the budget"),
    ExitCode(EXIT_INTERRUPTED, "EXIT_INTERRUPTED", "every command", "interrupted by Ctrl-C (SIGINT)"),
)


def markdown() -> str:
    """docs/exit-codes.md: the table above as Markdown."""
    lines = [
        "# Exit codes",
        "",
        "Every `hexapose` command uses these exit codes; a code means the same in every command.",
        "A usage error exits 1 like every other expected failure, never with a code that a command",
        "uses for a result (`hexapose status --bogus` exits 1, not 2).  `--debug` (before the command:",
        "`hexapose --debug replay info LOG`) shows the full traceback instead of the one-line error.",
        "",
        "| code | commands | meaning |",
        "| ---: | --- | --- |",
    ]
    lines += [f"| {e.code} | {e.commands} | {e.meaning} |" for e in TABLE]
    lines += [
        "",
        "A log with damaged or cut-off parts is not an error for `replay info`, `replay solve` and",
        "`replay export`: they read what is whole, exit 0 and print one `warning: ...` line on stderr",
        "naming the first damaged chunk (its number and byte offset) and how many chunks and messages",
        "they skipped.  `replay recover` exits 0 once it has written the parts that are whole.",
        "",
        "This page is generated from `hexapose.daemon.cli.exitcodes.TABLE`",
        "(`python -m hexapose.daemon.cli.exitcodes > docs/exit-codes.md`); a test keeps the two equal.",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":  # pragma: no cover
    print(markdown(), end="")
