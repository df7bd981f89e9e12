"""Validation helpers shared by every layer: :class:`ConfigError` and field checks.

This is the bottom of the package: it imports nothing from ``evloc_drake``, so ``models/``,
``estimation/``, ``data/`` and ``systems/`` may validate their own configs without importing
``scenarios/``.
"""
import argparse
import math
import sys

__all__ = ["ConfigError", "DataError", "OneLineArgumentParser", "check_fields", "get_field", "non_finite"]


class ConfigError(ValueError):
    """A configuration value outside what is allowed; the message names field, value and range."""


class DataError(ValueError):
    """A data file (log, bag, data set) that is missing, damaged or implausible; the message names the
    file (and line where there is one).  ``evloc`` prints it as one line and exits with code 2."""


class OneLineArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose usage errors are one line on stderr and exit code 2, like
    every other user error here (argparse's own prints the usage block first). Subcommands made with
    ``add_subparsers`` inherit it."""

    def error(self, message):
        print(f"{self.prog}: error: {' '.join(message.split())} (--help for usage)", file=sys.stderr)
        sys.exit(2)


def get_field(obj, path):
    """``obj.a.b`` for the dotted ``path`` ``"a.b"``."""
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def check_fields(obj, choices, ranges, prefix=""):
    """Check dotted fields of ``obj``: ``choices`` {path: allowed values}, ``ranges``
    {path: (lo, hi, closed)} (closed: lo <= v <= hi, else lo < v <= hi). Raises ConfigError naming
    the field (``prefix`` + path), the value and what is allowed."""
    for path, allowed in choices.items():
        v = get_field(obj, path)
        if v not in allowed:
            raise ConfigError(f"{prefix}{path} = {v!r} is not allowed; allowed values: {', '.join(allowed)}")
    for path, (lo, hi, closed) in ranges.items():
        v = get_field(obj, path)
        number = isinstance(v, (int, float)) and not isinstance(v, bool)
        ok = number and ((lo <= v <= hi) if closed else (lo < v <= hi))
        if not ok:
            bracket = "[" if closed else "("
            raise ConfigError(f"{prefix}{path} = {v!r} is out of range; allowed {bracket}{lo}, {hi}]")


def non_finite(value) -> bool:
    """NaN or infinity, parsed (YAML ``.nan``, ``.inf``) or left as text (``nan``, ``-inf``)."""
    if isinstance(value, float):
        return not math.isfinite(value)
    return isinstance(value, str) and value.strip().lower().lstrip("+-.") in ("nan", "inf", "infinity")
