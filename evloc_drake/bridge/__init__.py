"""Hardware-in-the-loop bridge: Drake systems over CAN (python-can + cantools DBC) and MAVLink
(pymavlink, network endpoints only), clocks, record/replay and the HIL station.

Modules: :mod:`.can`, :mod:`.mavlink`, :mod:`.clock` (``build_hil``, ``run_hil``,
``replay_hil``), :mod:`.hil_cli` (``evloc hil``).
"""
