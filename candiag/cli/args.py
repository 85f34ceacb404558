"""Argument types shared by the subcommands: a bad number is a usage error
(exit 2) that says what was expected, never a NaN that runs on."""

from __future__ import annotations

import argparse
import math
from typing import Callable


def integer(lo: int) -> Callable[[str], int]:
    """An integer >= ``lo``."""
    def convert(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"expected an integer >= {lo}, got {value}")
        return value

    return convert


def positive(text: str) -> float:
    """A finite number > 0 (a time)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text}")
    return value
