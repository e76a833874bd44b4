"""The speed of a simulation run: simulated seconds per wall second, as `--speed` gives it.

One parser for every command that takes `--speed` (`snakefly sitl`, `snakefly fly`), kept in a module of
its own that imports nothing heavy: the bridge's command line uses it and must not load the SITL or
JSBSim (tests/test_bridge_noimport.py).
"""

from __future__ import annotations

import argparse
import math

SPEED_MAX_WORDS = ("max", "inf", "fast")
"""Words meaning "as fast as the machine allows" (math.inf)."""


def parse_speed(text: str) -> float:
    """`--speed` as argparse's `type=`: a positive factor (1 = real time) or 'max' (math.inf).

    Raises argparse.ArgumentTypeError, so argparse reports the option, the value and the fix.
    """
    if text.strip().lower() in SPEED_MAX_WORDS:
        return math.inf
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (value > 0.0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"expected a positive factor (1 = real time) or 'max', got {text!r}")
    return value
