"""Small thread-safe LRU caches: :class:`LRU` of any values (stored fragments), :class:`LRUCache`
of float32 vectors (string embeddings, mesh features)."""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Any, Hashable

import numpy as np


class LRU:
    """At most ``size`` values by key, least recently used evicted first; ``hits`` and ``misses``
    count :meth:`get`. Thread-safe."""

    def __init__(self, size: int):
        self.size = int(size)
        self._data: OrderedDict[Hashable, Any] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, key: Hashable) -> Any | None:
        """The value (now the most recently used), or None."""
        with self._lock:
            v = self._data.get(key)
            if v is None:
                self.misses += 1
                return None
            self._data.move_to_end(key)
            self.hits += 1
            return v

    def put(self, key: Hashable, value: Any) -> None:
        if self.size <= 0:
            return
        with self._lock:
            self._data[key] = value
            self._data.move_to_end(key)
            while len(self._data) > self.size:
                self._data.popitem(last=False)

    def pop(self, key: Hashable) -> None:
        with self._lock:
            self._data.pop(key, None)

    def clear(self) -> None:
        with self._lock:
            self._data.clear()

    def __contains__(self, key: Hashable) -> bool:  # no use recorded
        return key in self._data

    def __len__(self) -> int:
        return len(self._data)


class LRUCache(LRU):
    """An :class:`LRU` of float32 vectors, stored as read-only owned copies."""

    def put(self, key: Hashable, value: np.ndarray) -> None:
        v = np.array(value, dtype=np.float32)  # an owned copy
        v.setflags(write=False)
        super().put(key, v)
