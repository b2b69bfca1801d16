"""DBC files shipped with hexapose (package data): ``hexapose.dbc.path(name)``."""

from importlib import resources
from pathlib import Path


def path(name: str = "hexapose.dbc") -> Path:
    """Filesystem path of a shipped DBC file."""
    return Path(str(resources.files("hexapose.dbc") / name))
