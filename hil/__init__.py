"""Wire side of the HIL bridge: the CAN database and device emulators (run as separate processes)."""
