"""ClientWatch: what a handler awaiting a plan sees when its client goes away, or time runs out.
The ASGI receive channel is the boundary: a real starlette Request over a receive callable that
reports the disconnect when the test says so."""

from __future__ import annotations

import asyncio

import pytest
from starlette.requests import ClientDisconnect, Request

from vadv2.service.decoding import ClientWatch


def request_that_disconnects(gone: asyncio.Event) -> Request:
    async def receive():
        await gone.wait()
        return {"type": "http.disconnect"}

    return Request({"type": "http", "method": "POST", "path": "/plan", "headers": []}, receive)


def test_the_result_arrives_and_the_watch_stops():
    async def main():
        gone = asyncio.Event()
        watch = ClientWatch(request_that_disconnects(gone))
        future = asyncio.get_running_loop().create_future()
        asyncio.get_running_loop().call_later(0.01, future.set_result, "row")
        result = await watch.result(future, timeout=5)
        watch.close()
        await asyncio.sleep(0)
        return result, watch.gone

    result, gone_task = asyncio.run(main())
    assert result == "row"
    assert gone_task.cancelled()


def test_a_client_that_goes_away_cancels_the_awaited_plan():
    async def main():
        gone = asyncio.Event()
        watch = ClientWatch(request_that_disconnects(gone))
        future = asyncio.get_running_loop().create_future()  # a queued plan nobody answers
        asyncio.get_running_loop().call_later(0.01, gone.set)
        with pytest.raises(ClientDisconnect):
            await watch.result(future, timeout=5)
        watch.close()
        return future

    future = asyncio.run(main())
    assert future.cancelled()  # the batcher drops a cancelled job without running it


def test_a_result_that_never_comes_times_out_and_is_cancelled():
    async def main():
        watch = ClientWatch(request_that_disconnects(asyncio.Event()))
        future = asyncio.get_running_loop().create_future()
        with pytest.raises(TimeoutError, match="no result within 0.0 s"):
            await watch.result(future, timeout=0.02)
        watch.close()
        return future

    assert asyncio.run(main()).cancelled()


def test_a_cancelled_handler_is_cancelled_not_reported_as_a_disconnect():
    async def main():
        watch = ClientWatch(request_that_disconnects(asyncio.Event()))
        future = asyncio.get_running_loop().create_future()
        handler = asyncio.ensure_future(watch.result(future, timeout=5))
        await asyncio.sleep(0.01)
        handler.cancel()  # server shutdown
        with pytest.raises(asyncio.CancelledError):
            await handler
        watch.close()
        return future

    assert asyncio.run(main()).cancelled()
