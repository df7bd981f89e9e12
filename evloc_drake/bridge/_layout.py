"""Named slots over a numpy vector: the bridge's layout convention.

``namedview(name, fields)`` has the API subset of ``pydrake.common.containers.namedview`` the
bridge uses (a view class over an array of exactly ``len(fields)`` entries: ``v.field`` reads and
writes ``value[i]``, ``v[:]``, ``get_fields()``), without its ``hasattr`` check on every write,
which made the 5-ms polls 1.5x slower. Unknown attribute names raise AttributeError (slots).
Swap for the project's ``evloc_drake.layouts`` once it exists.
"""
from __future__ import annotations


def namedview(name: str, fields) -> type:
    fields = tuple(fields)
    if len(set(fields)) != len(fields):
        raise ValueError(f"{name}: repeated field names in {fields}")

    def __init__(self, value):
        if len(value) != len(fields):
            raise ValueError(f"{name} needs {len(fields)} values, got {len(value)}")
        object.__setattr__(self, "_value", value)

    def __getitem__(self, i):
        return self._value[i]

    def __setitem__(self, i, v):
        self._value[i] = v

    def __len__(self):
        return len(fields)

    def __repr__(self):
        return f"{name}({', '.join(f'{f}={self._value[i]!r}' for i, f in enumerate(fields))})"

    ns = {"__slots__": ("_value",), "__init__": __init__, "__getitem__": __getitem__,
          "__setitem__": __setitem__, "__len__": __len__, "__repr__": __repr__,
          "_fields": fields, "get_fields": classmethod(lambda cls: fields)}
    for i, f in enumerate(fields):
        ns[f] = property(lambda self, i=i: self._value[i],
                         lambda self, v, i=i: self._value.__setitem__(i, v))
    return type(name, (), ns)
