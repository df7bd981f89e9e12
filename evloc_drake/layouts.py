"""Named slots of state vectors and vector ports: one convention for the whole package.

A :class:`Layout` names the entries of a vector once. Its attributes are plain ``int`` indices (cheap in
the hot paths of the LeafSystems), :meth:`Layout.span` gives the slice over a run of named fields, and
:meth:`Layout.view` wraps an array in pydrake's ``namedview`` for readers who want ``v.field`` access::

    REPLY = Layout("GlobalReply", ("seq", "x", "y", "theta", ...))
    reply[REPLY.seq]                     # int index
    reply[REPLY.span("x", "theta")]      # slice(1, 4)
    REPLY.view(reply).T_ss               # named read (and write) through a view
    stats[:, STATS.global_corrections]   # a column of a log

This module imports nothing from ``evloc_drake`` (it sits at the bottom with ``validation``) and needs
only numpy unless :meth:`Layout.view` is called.
"""
from __future__ import annotations

from typing import Iterable

__all__ = ["Layout"]

_RESERVED = frozenset({"name", "fields", "size", "span", "view", "index", "zeros"})


class Layout:
    """Field names of a vector, each an ``int`` attribute (its index); ``size`` is the vector length."""

    def __init__(self, name: str, fields: Iterable[str]):
        fields = tuple(fields)
        if len(set(fields)) != len(fields):
            raise ValueError(f"layout {name}: duplicate field names in {fields}")
        clash = _RESERVED.intersection(fields)
        if clash:
            raise ValueError(f"layout {name}: field names {sorted(clash)} are reserved")
        self.name = name
        self.fields = fields
        self.size = len(fields)
        for i, f in enumerate(fields):
            setattr(self, f, i)
        self._view = None

    def index(self, field: str) -> int:
        """Index of ``field``; ValueError naming the allowed fields for an unknown one."""
        try:
            return self.fields.index(field)
        except ValueError:
            raise ValueError(f"{self.name} has no field {field!r}; fields: {', '.join(self.fields)}") from None

    def span(self, first: str, last: str) -> slice:
        """The slice from ``first`` to ``last`` inclusive."""
        return slice(self.index(first), self.index(last) + 1)

    def view(self, array):
        """pydrake ``namedview`` over ``array`` (a 1-d vector of length ``size``; writes go through)."""
        if self._view is None:
            from pydrake.common.containers import namedview   # only here: numpy layers import this module
            self._view = namedview(self.name, self.fields)
        return self._view(array)

    def zeros(self):
        """A zero vector of this layout (numpy)."""
        import numpy as np
        return np.zeros(self.size)

    def __len__(self):
        return self.size

    def __iter__(self):
        return iter(self.fields)

    def __repr__(self):
        return f"Layout({self.name!r}, {self.fields!r})"
