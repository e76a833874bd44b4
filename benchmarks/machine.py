"""Benchmarks print `sim.machine.describe_machine()` with their figures (kept here for `benchmarks.machine`)."""

from __future__ import annotations

from sim.machine import describe_machine

__all__ = ["describe_machine"]
