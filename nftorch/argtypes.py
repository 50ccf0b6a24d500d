"""argparse argument types shared by the command lines (:mod:`nftorch.cli`, :mod:`nftorch.campaign.cli`)."""

from __future__ import annotations

import argparse
import math
from typing import Callable


def int_at_least(minimum: int, what: str):
    """argparse type: an integer >= ``minimum`` (``what`` names it in the error)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a {what} integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be a {what} integer, got {text!r}")
        return value

    return parse


positive_int = int_at_least(1, "positive")
nonnegative_int = int_at_least(0, "non-negative")


def _number(text: str, ok: Callable[[float], bool], what: str) -> float:
    """``text`` as a float for which ``ok`` holds, else an ArgumentTypeError saying it must be ``what``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
    if not ok(value):
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
    return value


def _finite_nonnegative(v: float) -> bool:
    return math.isfinite(v) and v >= 0


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    return _number(text, lambda v: math.isfinite(v) and v > 0, "a positive finite number")


def nonnegative_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    return _number(text, _finite_nonnegative, "a finite number >= 0")


#: what :func:`nonnegative_float_or_none` returns for ``none``
NONE = "none"


def nonnegative_float_or_none(text: str) -> float | str:
    """argparse type: a finite number >= 0, or ``none`` (returned as :data:`NONE`: the option's
    "no limit")."""
    if text.strip().lower() == NONE:
        return NONE
    return _number(text, _finite_nonnegative, "a finite number >= 0 or 'none'")


def positive_float_or_none(text: str) -> float | str:
    """argparse type: a finite number > 0, or ``none`` (returned as :data:`NONE`)."""
    if text.strip().lower() == NONE:
        return NONE
    return _number(text, lambda v: math.isfinite(v) and v > 0, "a positive finite number or 'none'")


def fraction(text: str) -> float:
    """argparse type: a number in [0, 1)."""
    return _number(text, lambda v: 0.0 <= v < 1.0, "a number in [0, 1)")
