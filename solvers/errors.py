"""The one error tree of hexapose.

It lives in the lowest layer (the pure solvers) so that every package can
import it.  Solver *outcomes* (ambiguous, degenerate, ...) are statuses of a
:class:`~hexapose.solvers.solution.Solution`, never exceptions: exceptions are
for bad input and broken environments.
"""

from __future__ import annotations

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing: `hexapose status` is kept light
if TYPE_CHECKING:  # annotations only: `hexapose status` imports this module and should not pay for pathlib
    from pathlib import Path


class HexaposeError(Exception):
    """Root of every error hexapose raises on purpose."""


class ConfigError(HexaposeError, ValueError):
    """A configuration (or geometry) file is wrong.

    The message always names the file and the key, so an operator can fix it
    without reading the code.
    """

    def __init__(self, message: str, *, file: str | Path | None = None, key: str | None = None):
        self.file = str(file) if file is not None else None
        self.key = key
        where = []
        if self.file:
            where.append(self.file)
        if key:
            where.append(f"key '{key}'")
        prefix = ": ".join([", ".join(where)]) if where else ""
        super().__init__(f"{prefix}: {message}" if prefix else message)


class GeometryError(ConfigError):
    """A geometry file (or dict) does not describe a valid machine."""


class MeasurementError(HexaposeError, ValueError):
    """A measurement does not fit the geometry (wrong count, non-finite value, ...)."""
