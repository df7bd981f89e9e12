"""Deterministic, context-free noise streams (see ARCHITECTURE.md, "Random noise").

``NoiseStream(seed, dim).normal(k)`` is the standard-normal vector for integer step ``k >= 0``.
Numbers are generated in blocks of ``block`` steps from
``numpy.random.default_rng([seed, block_index])``, so any k can be recomputed independently of
the call history (re-running a simulation from a fresh context gives identical numbers). Only the
last few blocks are cached, so long runs do not grow memory.
"""
from __future__ import annotations

import numpy as np

_UNIFORM_TAG = 1  # extra SeedSequence word that separates the uniform stream from the normal one


class NoiseStream:
    """Per-step noise vectors of length ``dim``, deterministic in (seed, k)."""

    __slots__ = ("seed", "dim", "block", "cache_blocks", "_normal", "_uniform")

    def __init__(self, seed: int, dim: int, block: int = 4096, cache_blocks: int = 2):
        seed = int(seed)
        if seed < 0:
            raise ValueError("seed must be >= 0")
        if int(dim) < 1 or int(block) < 1:
            raise ValueError("dim and block must be >= 1")
        self.seed = seed
        self.dim = int(dim)
        self.block = int(block)
        self.cache_blocks = max(1, int(cache_blocks))
        self._normal = {}   # block index -> (block, dim) array, insertion order = age
        self._uniform = {}

    def _get(self, cache, k, uniform):
        k = int(k)
        if k < 0:
            raise ValueError("step index k must be >= 0")
        bi, off = divmod(k, self.block)
        arr = cache.get(bi)
        if arr is None:
            if uniform:
                arr = np.random.default_rng([self.seed, bi, _UNIFORM_TAG]).random((self.block, self.dim))
            else:
                arr = np.random.default_rng([self.seed, bi]).standard_normal((self.block, self.dim))
            if len(cache) >= self.cache_blocks:
                del cache[next(iter(cache))]  # evict the oldest block
            cache[bi] = arr
        return arr[off].copy()

    def normal(self, k) -> np.ndarray:
        """Standard-normal vector, shape (dim,), for step k."""
        return self._get(self._normal, k, False)

    def uniform(self, k) -> np.ndarray:
        """Uniform [0, 1) vector, shape (dim,), for step k (independent of ``normal``)."""
        return self._get(self._uniform, k, True)
