"""evloc-drake: event-based sensor fusion and cooperative localization as Drake systems."""
__version__ = "0.1.0"
