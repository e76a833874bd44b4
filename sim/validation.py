"""The checks every config class runs on its fields, with one wording for what was wrong and how to fix it.

A config's `__post_init__` names its fields; these functions raise `ValueError` naming the class, the field
and the value (`SafetyConfig.max_state_age_s = -1: must be a positive finite number of seconds`). The
command lines turn that into a one-line user error. Booleans are refused where numbers are wanted (`True`
is an int to Python, never a rate or a length to a user); numpy's number types are numbers (`numbers.Real`,
`numbers.Integral`), numpy's bool is not.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable

__all__ = ["is_finite_number", "require_fields_positive", "require_non_negative", "require_positive",
           "require_whole_number"]


def is_finite_number(value: object) -> bool:
    """Whether `value` is a real number (int, float, numpy's numbers; not a bool) and finite."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def require_positive(owner: str, name: str, value: object, *, unit: str = "", allow_none: bool = False,
                     none_means: str = "") -> None:
    """Raise unless `value` is a positive finite number (or None where `allow_none`).

    `owner` is the config class's name, `unit` words the number ("seconds", "Hz"), `none_means` what None
    does, for the message ("no rate limit").
    """
    if value is None and allow_none:
        return
    if is_finite_number(value) and value > 0:  # type: ignore[operator]
        return
    what = "a positive finite number" + (f" of {unit}" if unit else "")
    if allow_none:
        what += " or None" + (f" ({none_means})" if none_means else "")
    raise ValueError(f"{owner}.{name} = {value!r}: must be {what}")


def require_fields_positive(config: object, names: Iterable[str], *, unit: str = "", allow_none: bool = False,
                            none_means: str = "") -> None:
    """`require_positive` on each named field of a config object (its class name is the owner)."""
    owner = type(config).__name__
    for name in names:
        require_positive(owner, name, getattr(config, name), unit=unit, allow_none=allow_none,
                         none_means=none_means)


def require_non_negative(owner: str, name: str, value: object, *, unit: str = "", zero_means: str = "") -> None:
    """Raise unless `value` is a finite number >= 0 (`zero_means` says what 0 does, for the message)."""
    if is_finite_number(value) and value >= 0:  # type: ignore[operator]
        return
    what = "a finite number" + (f" of {unit}" if unit else "") + " >= 0" + (f" (0: {zero_means})" if zero_means else "")
    raise ValueError(f"{owner}.{name} = {value!r}: must be {what}")


def require_whole_number(owner: str, name: str, value: object, *, minimum: int = 0, unit: str = "") -> None:
    """Raise unless `value` is an integer (int or numpy's; not a bool) of at least `minimum`."""
    if isinstance(value, numbers.Integral) and not isinstance(value, bool) and value >= minimum:
        return
    what = "a whole number" + (f" of {unit}" if unit else "")
    raise ValueError(f"{owner}.{name} = {value!r}: must be {what} >= {minimum}")
