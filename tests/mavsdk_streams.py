"""Waiting on MAVSDK telemetry streams, for the tests that fly the SITL with MAVSDK (gRPC and native)."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable
from typing import Any


async def first_item(stream: AsyncIterator[Any], predicate: Callable[[Any], bool], timeout_s: float,
                     what: str) -> Any:
    """The first item of a MAVSDK stream that satisfies `predicate`, within `timeout_s` (wall clock).

    The stream is closed afterwards (the native binding's `finally` unsubscribes from the C library, the
    gRPC one's ends its call), so no callback of a finished wait keeps running.
    """
    async def scan() -> Any:
        async with contextlib.aclosing(stream) as items:  # type: ignore[type-var]
            async for item in items:
                if predicate(item):
                    return item
        raise AssertionError(f"stream ended before {what}")
    try:
        return await asyncio.wait_for(scan(), timeout_s)
    except TimeoutError:
        raise AssertionError(f"MAVSDK: timed out after {timeout_s} s waiting for {what}") from None
