"""argparse value types shared by the commands."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0 (argparse turns the error into a one-line usage error)."""
    value = _finite(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number > 0")
    return value


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    value = _finite(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number >= 0")
    return value


# ROS_DOMAIN_ID's range: DDS maps a domain to UDP ports, and above 232 they pass 65535 (REP 2000 notes).
MAX_ROS_DOMAIN_ID = 232


def ros_domain_id(text: str) -> int:
    """A ROS_DOMAIN_ID, 0 to MAX_ROS_DOMAIN_ID."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 0 <= value <= MAX_ROS_DOMAIN_ID:
        raise argparse.ArgumentTypeError(f"{value} is not a ROS domain id (0 to {MAX_ROS_DOMAIN_ID})")
    return value


def int_in(low: int, high: int) -> Callable[[str], int]:
    """An argparse type: an integer from `low` to `high`."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{value} is not in {low}..{high}")
        return value

    return parse


def float_in(low: float, high: float) -> Callable[[str], float]:
    """An argparse type: a finite number from `low` to `high` (`low` excluded when it is 0)."""

    def parse(text: str) -> float:
        value = _finite(text)
        if not (low < value if low == 0 else low <= value) or value > high:
            shown = f"> 0 and at most {high:g}" if low == 0 else f"in {low:g}..{high:g}"
            raise argparse.ArgumentTypeError(f"{text!r} must be a number {shown}")
        return value

    return parse
