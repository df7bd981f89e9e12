"""Queues between reader threads and the diagram, and recorded messages handed back at the poll times
they were consumed live (CAN and MAVLink replay)."""
import collections
import queue

import numpy as np


def drain(box: queue.SimpleQueue) -> list:
    """Everything a reader thread has queued so far, oldest first, without blocking."""
    out = []
    while True:
        try:
            out.append(box.get_nowait())
        except queue.Empty:
            return out


class TimedQueues:
    """Items keyed by id/type, each with its record time; ``take`` pops those due by time ``t``."""

    EPS = 1e-5

    def __init__(self, entries):
        """``entries``: iterable of ``(t, key, item)`` in any order."""
        entries = sorted(entries, key=lambda e: e[0])
        self._by_key = collections.defaultdict(collections.deque)
        for t, key, item in entries:
            self._by_key[key].append((t, item))
        self._t = np.array([e[0] for e in entries], float)
        self._keys = [e[1] for e in entries]

    def take(self, keys, t):
        """Items of ``keys`` recorded up to ``t``, oldest first."""
        out = []
        for k in keys:
            d = self._by_key.get(k)
            while d and d[0][0] <= t + self.EPS:
                out.append(d.popleft())
        out.sort(key=lambda ti: ti[0])
        return [item for _, item in out]

    def count(self, t) -> int:
        """How many items were recorded up to ``t``."""
        return int(np.searchsorted(self._t, t + self.EPS, side="right"))

    def keys_until(self, t):
        """The keys of the items recorded up to ``t``."""
        return self._keys[:self.count(t)]


class FrozenDict(dict):
    """A dict that is never changed after it is built, so Drake's copies of the abstract state share it:
    every unrestricted update clones the whole diagram's state, and ``Value[object]`` clones by
    ``copy.deepcopy`` (with 80 subscribers that was most of an on-arrival step's time)."""

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self


class FrozenTuple(tuple):
    """A tuple shared by Drake's state copies (see :class:`FrozenDict`)."""

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self
