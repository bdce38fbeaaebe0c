"""The token cache of the service: one lookup per token at a time, shared by its concurrent
requests (a failure reaches them all, a request that goes away cancels it for none), entries
that expire, and clear() winning over a lookup that was under way."""

from __future__ import annotations

import asyncio
import threading
import time

from cbrlhf.labeling.api.deps import PrincipalCache
from cbrlhf.labeling.principal import Principal


class CountingCache(PrincipalCache):
    def __init__(self, ttl_s: float, fail: bool = False):
        super().__init__(ttl_s)
        self.loads = 0
        self.fail = fail
        self._lock = threading.Lock()

    def _load(self, engine, token):  # on a worker thread, as the real lookup
        with self._lock:
            self.loads += 1
        time.sleep(0.05)  # long enough for every concurrent request to arrive meanwhile
        if self.fail:
            raise ConnectionError("database gone")
        if token != "good":
            return None
        return Principal(id=7, name="ann", role="annotator", experiments=frozenset())


def _many(cache: PrincipalCache, token: str, n: int):
    async def run():
        return await asyncio.gather(*(cache.get(None, token) for _ in range(n)),
                                    return_exceptions=True)
    return asyncio.run(run())


def test_concurrent_requests_of_one_token_share_one_lookup():
    cache = CountingCache(ttl_s=60)
    answers = _many(cache, "good", 32)
    assert cache.loads == 1
    assert all(a == answers[0] and a.id == 7 for a in answers)
    _many(cache, "good", 8)
    assert cache.loads == 1  # still cached


def test_an_expired_entry_is_looked_up_again_and_unknown_tokens_are_remembered_apart():
    cache = CountingCache(ttl_s=0.0)
    _many(cache, "good", 4)
    _many(cache, "good", 4)
    assert cache.loads == 2
    assert _many(cache, "bad", 4) == [None] * 4
    _many(cache, "bad", 1)  # remembered as unknown for unknown_ttl_s (30 s), not ttl_s
    assert cache.loads == 3
    cache.unknown_ttl_s = 0.0
    cache.clear()
    _many(cache, "bad", 1)
    _many(cache, "bad", 1)
    assert cache.loads == 5


def test_a_failed_lookup_reaches_every_waiter_and_the_next_request_tries_again():
    cache = CountingCache(ttl_s=60, fail=True)
    answers = _many(cache, "good", 5)
    assert cache.loads == 1
    assert all(isinstance(a, ConnectionError) for a in answers)
    cache.fail = False
    assert _many(cache, "good", 1)[0].id == 7
    assert cache.loads == 2


def test_clear_forgets_everything():
    cache = CountingCache(ttl_s=60)
    _many(cache, "good", 1)
    cache.clear()
    _many(cache, "good", 1)
    assert cache.loads == 2


def test_a_request_that_goes_away_does_not_cancel_the_lookup_for_the_others():
    cache = CountingCache(ttl_s=60)

    async def run():
        first = asyncio.ensure_future(cache.get(None, "good"))
        others = [asyncio.ensure_future(cache.get(None, "good")) for _ in range(3)]
        await asyncio.sleep(0.01)  # all four wait on the one lookup
        first.cancel()
        return await asyncio.gather(*others), first.cancelled()

    answers, cancelled = asyncio.run(run())
    assert cancelled and cache.loads == 1
    assert all(a.id == 7 for a in answers)


def test_a_lookup_begun_before_clear_is_not_remembered():
    cache = CountingCache(ttl_s=60)

    async def run():
        lookup = asyncio.ensure_future(cache.get(None, "good"))
        await asyncio.sleep(0.01)
        cache.clear()  # e.g. an admin revoked tokens meanwhile
        await lookup
        await cache.get(None, "good")

    asyncio.run(run())
    assert cache.loads == 2
