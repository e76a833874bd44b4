"""The config field checks of sim/validation.py: what passes, what fails, and what the message names."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from sim.validation import (
    is_finite_number,
    require_fields_positive,
    require_non_negative,
    require_positive,
    require_whole_number,
)


@dataclass(frozen=True)
class _Timeouts:
    connect_s: float = 1.0
    land_s: float | None = None


@pytest.mark.parametrize("value", [1, 0.5, 1e9])
def test_positive_finite_numbers_pass(value: float) -> None:
    require_positive("Cfg", "x", value)


@pytest.mark.parametrize("value", [0, -1.0, math.inf, math.nan, True, "1", None])
def test_everything_else_fails_naming_class_field_and_value(value: object) -> None:
    with pytest.raises(ValueError) as err:
        require_positive("Cfg", "rate_hz", value, unit="Hz")
    assert str(err.value) == f"Cfg.rate_hz = {value!r}: must be a positive finite number of Hz"


def test_none_passes_only_where_allowed_and_the_message_says_what_it_means() -> None:
    require_positive("Cfg", "x", None, allow_none=True)
    with pytest.raises(ValueError, match=r"Cfg.x = -2: must be a positive finite number or None \(no limit\)"):
        require_positive("Cfg", "x", -2, allow_none=True, none_means="no limit")


def test_fields_are_checked_on_the_config_by_its_class_name() -> None:
    require_fields_positive(_Timeouts(), ("connect_s",))
    require_fields_positive(_Timeouts(), ("land_s",), allow_none=True)
    with pytest.raises(ValueError, match=r"^_Timeouts.connect_s = 0.0: must be a positive finite number of seconds$"):
        require_fields_positive(_Timeouts(connect_s=0.0), ("connect_s",), unit="seconds")


def test_non_negative_and_whole_numbers() -> None:
    require_non_negative("Cfg", "m", 0.0)
    with pytest.raises(ValueError, match=r"Cfg.m = -0.1: must be a finite number of metres >= 0 \(0: off\)"):
        require_non_negative("Cfg", "m", -0.1, unit="metres", zero_means="off")
    require_whole_number("Cfg", "n", 0)
    for bad in (-1, 1.0, True):
        with pytest.raises(ValueError, match=r"must be a whole number >= 0"):
            require_whole_number("Cfg", "n", bad)
    with pytest.raises(ValueError, match=r"Cfg.n = 0: must be a whole number >= 1"):
        require_whole_number("Cfg", "n", 0, minimum=1)


def test_is_finite_number_refuses_bools_and_non_finite() -> None:
    assert is_finite_number(3) and is_finite_number(-2.5)
    assert not any(is_finite_number(v) for v in (True, math.inf, math.nan, "3", None))


def test_numpy_numbers_are_numbers_and_numpy_bools_are_not() -> None:
    assert all(is_finite_number(v) for v in (np.float32(0.5), np.float64(2.0), np.int64(3), np.uint8(1)))
    assert not any(is_finite_number(v) for v in (np.bool_(True), np.float64(np.inf), np.float32(np.nan)))
    require_positive("Cfg", "x", np.float32(0.5))
    require_whole_number("Cfg", "n", np.int64(3), minimum=1)
    for bad in (np.bool_(True), np.float64(3.0), np.int32(0)):
        with pytest.raises(ValueError, match=r"must be a whole number >= 1"):
            require_whole_number("Cfg", "n", bad, minimum=1)
