"""Named registries of extension points (filter variants, triggers, global sensors): a dict with a
registration that refuses to overwrite and a lookup whose error names the allowed keys.

At the bottom of the package with ``validation`` and ``layouts``: imports nothing from ``evloc_drake``
except ``validation``.
"""
from evloc_drake.validation import ConfigError

__all__ = ["Registry"]


class Registry(dict):
    """``name -> entry`` in registration order. ``field`` names the configuration field whose values are
    the keys (for messages, e.g. ``"filter.name"``)."""

    def __init__(self, field: str):
        super().__init__()
        self.field = field

    def register(self, name: str, entry, replace: bool = False):
        """Add ``entry`` under ``name`` (ValueError if the name is taken, unless ``replace``)."""
        if name in self and not replace:
            raise ValueError(f"{self.field} = {name!r} is already registered")
        self[name] = entry
        return entry

    def unregister(self, name: str) -> None:
        self.pop(name, None)

    def lookup(self, name: str):
        """The entry of ``name``; ConfigError (a ValueError) naming the allowed keys for an unknown one."""
        try:
            return self[name]
        except (KeyError, TypeError):
            raise ConfigError(f"{self.field} = {name!r} is not allowed; allowed values: {', '.join(self)}") from None
