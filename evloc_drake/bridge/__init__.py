"""Hardware-in-the-loop bridge: Drake systems over CAN (python-can + cantools DBC) and MAVLink
(pymavlink, network endpoints only), clocks, record/replay and the HIL station.

Modules: :mod:`.can` (interface, subscriber, publisher, frame check, ASC reader), :mod:`.nxt`
(the NXT adapters: frames <-> the core's ports, with the encoder, stale-data and reply gates),
:mod:`.mavlink` (interface, GPS gate, set-points, publishers, tlog reader), :mod:`.clock`
(wall-clock pacing, per-cycle timing), :mod:`.station` (``build_hil`` with the transport registry,
``run_hil``, ``replay_hil``), :mod:`.hil_cli` (``evloc hil``).
"""
