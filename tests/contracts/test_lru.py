"""shared.lru.BoundedLru: the bound holds, the least recently used goes first, a refused entry
is rebuilt, and concurrent callers build one key once."""

from __future__ import annotations

import threading

import pytest

from shared.lru import BoundedLru


def test_the_least_recently_used_entry_is_evicted_at_the_bound() -> None:
    lru: BoundedLru[int, str] = BoundedLru(2)
    built: list[int] = []

    def make(k: int):
        return lambda: (built.append(k), f"v{k}")[1]

    assert lru.get_or_make(1, make(1)) == "v1"
    assert lru.get_or_make(2, make(2)) == "v2"
    assert lru.get_or_make(1, make(1)) == "v1"  # a hit: 1 is now the most recent
    assert lru.get_or_make(3, make(3)) == "v3"  # evicts 2, not 1
    assert len(lru) == 2 and 1 in lru and 3 in lru and 2 not in lru
    assert lru.evicted == 1
    assert lru.get_or_make(2, make(2)) == "v2"  # rebuilt on its next use
    assert built == [1, 2, 3, 2]


def test_an_entry_the_check_refuses_is_rebuilt_in_place() -> None:
    lru: BoundedLru[str, tuple[str, int]] = BoundedLru(4)
    lru.get_or_make("k", lambda: ("old", 1))
    assert lru.get_or_make("k", lambda: ("new", 2), still_valid=lambda v: v[0] == "new") == ("new", 2)
    assert lru.get_or_make("k", lambda: ("newer", 3), still_valid=lambda v: v[0] == "new") == ("new", 2)
    assert len(lru) == 1 and lru.evicted == 0


def test_concurrent_callers_build_a_key_once() -> None:
    lru: BoundedLru[str, int] = BoundedLru(8)
    calls = []
    gate = threading.Barrier(8)

    def make() -> int:
        calls.append(1)
        return 42

    def worker() -> None:
        gate.wait()
        assert lru.get_or_make("k", make) == 42

    threads = [threading.Thread(target=worker) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(5)
    assert len(calls) == 1


def test_a_bound_below_one_is_refused() -> None:
    with pytest.raises(ValueError, match="at least 1"):
        BoundedLru(0)
