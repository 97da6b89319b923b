"""A bounded, thread-safe least-recently-used map for what a process builds once and serves
many times (a signed policy blob per line and version): without a bound such a cache holds
every version a long run ever trained."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")


class BoundedLru(Generic[K, V]):
    def __init__(self, max_entries: int) -> None:
        if max_entries < 1:
            raise ValueError(f"max_entries must be at least 1, got {max_entries}")
        self.max_entries = max_entries
        self._items: OrderedDict[K, V] = OrderedDict()
        self._lock = threading.Lock()
        self.evicted = 0
        """Entries pushed out by the bound (rebuilt on their next use)."""

    def get_or_make(self, key: K, make: Callable[[], V], still_valid: Callable[[V], bool] | None = None) -> V:
        """The value for `key`, built by `make` (under the lock: two threads never build one
        key twice) when absent or when `still_valid` refuses the cached one."""
        with self._lock:
            value = self._items.get(key)
            if value is not None and (still_valid is None or still_valid(value)):
                self._items.move_to_end(key)
                return value
            value = self._items[key] = make()
            self._items.move_to_end(key)
            while len(self._items) > self.max_entries:
                self._items.popitem(last=False)
                self.evicted += 1
            return value

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key: object) -> bool:
        return key in self._items
