"""Device emulators that speak only CAN and MAVLink: ``python -m hil.devices.<name> --help``."""
