"""Device emulators that speak only CAN and MAVLink: ``python -m evloc_drake.hil.devices.<name> --help``."""
