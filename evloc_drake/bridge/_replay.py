"""Queues between reader threads and the diagram, and recorded messages handed back at the poll times
they were consumed live (CAN and MAVLink replay)."""
import collections
import math
import queue
import threading
from pathlib import Path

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

    def __init__(self, entries, counted=None):
        """``entries``: iterable of ``(t, key, item)`` in any order. ``counted``: ``(t, key)`` of every
        received item for :meth:`count` / :meth:`keys_until` (default: the entries themselves)."""
        entries = sorted(entries, key=lambda e: e[0])
        self._by_key = collections.defaultdict(collections.deque)
        for t, key, item in entries:
            self._by_key[key].append((t, item))
        cnt = sorted(counted, key=lambda e: e[0]) if counted is not None else [(e[0], e[1]) for e in entries]
        self._t = np.array([e[0] for e in cnt], float)
        self._keys = [e[1] for e in cnt]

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


class RecordIndex:
    """The replay index of a recording: for every *received* record of the log (in file order) its
    key, its stamp as written in the log, the poll that counted it (``counted``: the interface's
    receive counters) and the poll whose subscriber took it (``taken``; NaN when none did).

    The log itself (``can.asc``, ``mavlink.tlog``) holds every message in and out, stamped when it
    was received or sent, as a standard log does; the index (``<log>.polls.npz``) is what makes the
    replay exact: the simulated instants at which the live run used each message. The reader thread
    adds records (:meth:`add`, under :attr:`lock`), the polls mark them."""

    def __init__(self, t0: float = 0.0):
        self.t0 = float(t0)              # wall time [s] of the log's time 0 (its marker)
        self.lock = threading.Lock()
        self.keys: list = []
        self.stamps: list = []
        self.counted: list = []
        self.taken: list = []
        self._open: dict = {}            # id(message) -> (record, message) until a subscriber takes it
        self._n_counted = 0

    def add(self, msg, key: str, stamp) -> int:
        """A received record (call with :attr:`lock` held)."""
        j = len(self.keys)
        self.keys.append(key)
        self.stamps.append(stamp)
        self.counted.append(math.nan)
        self.taken.append(math.nan)
        self._open[id(msg)] = (j, msg)
        return j

    def count(self, t: float, upto: int | None = None) -> None:
        """The records received so far (or the first ``upto``) are counted by the poll at ``t``."""
        with self.lock:
            n = len(self.keys) if upto is None else min(upto, len(self.keys))
            for j in range(self._n_counted, n):
                self.counted[j] = t
            self._n_counted = max(self._n_counted, n)

    def take(self, msgs, t: float) -> None:
        """``msgs`` were taken by a subscriber's poll at ``t`` (the first taker counts)."""
        with self.lock:
            for m in msgs:
                e = self._open.pop(id(m), None)
                if e is not None and e[1] is m:
                    self.taken[e[0]] = t

    def forget(self, msgs) -> None:
        """No subscriber will take ``msgs`` (unknown ids): stop tracking them."""
        self.take(msgs, math.nan)

    def save(self, path) -> None:
        with self.lock:
            np.savez(path, t0=self.t0, key=np.asarray(self.keys, dtype=str), stamp=np.asarray(self.stamps, float),
                     counted=np.asarray(self.counted, float), taken=np.asarray(self.taken, float))


def index_path(log_path) -> Path:
    """The replay index written beside ``log_path`` (``can.asc`` -> ``can.asc.polls.npz``)."""
    p = Path(log_path)
    return p.with_name(p.name + ".polls.npz")


def load_index(log_path) -> dict | None:
    """The arrays of a recording's replay index, or None when there is none (a log from elsewhere)."""
    p = index_path(log_path)
    if not p.is_file():
        return None
    try:
        with np.load(p) as z:
            out = {k: z[k] for k in ("key", "stamp", "counted", "taken")}
            out["t0"] = float(z["t0"]) if "t0" in z.files else 0.0
            return out
    except (OSError, ValueError, KeyError):
        return None


def align(records, index: dict, tol: float):
    """Pair the received ``records`` ``[(key, stamp, item), ...]`` of a log (file order; damaged lines
    already dropped) with the ``index`` entries, in order: an entry is skipped until one with the same
    key and a stamp within ``tol`` comes (records the index does not know are left out). Returns
    ``[(counted, taken, key, item), ...]`` and the number of index entries without a record."""
    keys, stamps = index["key"], index["stamp"]
    counted, taken = index["counted"], index["taken"]
    out, p, n = [], 0, len(keys)
    for key, stamp, item in records:
        q = p
        while q < n and not (keys[q] == key and abs(stamps[q] - stamp) <= tol):
            q += 1
        if q == n:
            continue
        out.append((float(counted[q]), float(taken[q]), key, item))
        p = q + 1
    return out, n - len(out)
