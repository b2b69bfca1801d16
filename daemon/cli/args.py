"""Argument types shared by the commands: numbers that must make sense.

argparse's plain ``type=float`` accepts ``nan``, ``inf`` and negative values
where they mean nothing (``play --speed nan``, ``status --timeout -1``); these
types refuse them, so the mistake is a usage error (one line, exit 1) naming
the flag.
"""

from __future__ import annotations

import argparse
import math
TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing: `hexapose status` is kept light
if TYPE_CHECKING:
    from typing import Callable


def _number(kind: type, low: float | None, strict: bool, what: str) -> Callable[[str], float | int]:
    def parse(text: str) -> float | int:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not math.isfinite(value) or (low is not None and (value <= low if strict else value < low)):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    parse.__name__ = what  # argparse names the type in some messages
    return parse


finite_float = _number(float, None, False, "a finite number")
positive_float = _number(float, 0.0, True, "a finite number > 0")
non_negative_float = _number(float, 0.0, False, "a finite number >= 0")
positive_int = _number(int, 0, True, "an integer > 0")
non_negative_int = _number(int, 0, False, "an integer >= 0")
