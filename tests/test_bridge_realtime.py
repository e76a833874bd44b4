"""bridge.realtime.request_scheduler_slice: the EEVDF slice request of the flight loop (no timing asserted here;
the latency it buys is benchmarks/bridge.py's to measure)."""

from __future__ import annotations

import math
import threading

import pytest

from bridge.config import FlightConfig
from bridge.realtime import DEFAULT_LATENCY_SLICE_S, current_slice_s, request_scheduler_slice, scheduler_name


def _in_new_thread(slice_s: float) -> tuple[str, float | None, float | None]:
    """Request in a thread of its own (the setting is per thread), so the test process keeps its slice."""
    out: list[tuple[str, float | None, float | None]] = []

    def run() -> None:
        before = current_slice_s()
        out.append((request_scheduler_slice(slice_s), before, current_slice_s()))

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    return out[0]


@pytest.mark.parametrize("slice_s", [0.0005, 0.002])
def test_short_slice_is_set_for_the_calling_thread_only(slice_s: float) -> None:
    main_before = current_slice_s()
    line, before, after = _in_new_thread(slice_s)
    assert scheduler_name() == "normal"
    if before is None:  # a kernel without per-task slices (before Linux 6.12): said so, nothing changed
        assert "no per-task slice" in line and after is None
    else:
        assert after == pytest.approx(slice_s, abs=1e-9), line
        assert f"slice {1e3 * slice_s:.2f} ms" in line
        assert current_slice_s() == main_before  # this thread's slice is untouched


@pytest.mark.parametrize("bad", [0.0, 0.00005, 0.5, math.nan, True, "0.001"])
def test_slice_outside_the_kernel_range_is_refused(bad: object) -> None:
    with pytest.raises(ValueError, match="scheduler slice"):
        request_scheduler_slice(bad)  # type: ignore[arg-type]


def test_flights_ask_for_the_default_slice_and_bad_values_are_refused() -> None:
    assert FlightConfig().scheduler_slice_s == DEFAULT_LATENCY_SLICE_S
    assert FlightConfig(scheduler_slice_s=None).scheduler_slice_s is None
    for bad in (0.5, 0.0, math.nan, True):
        with pytest.raises(ValueError, match=r"FlightConfig\.scheduler_slice_s"):
            FlightConfig(scheduler_slice_s=bad)  # type: ignore[arg-type]
