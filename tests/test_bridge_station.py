"""The HIL station's extension point: a toy transport is one class plus one registration, and the
station diagram runs with it; the station copies the caller's scenario and closes its links."""
import math

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.primitives import ConstantVectorSource

from evloc_drake.bridge import station as ST
from evloc_drake.scenarios.config import Scenario


class ConstantSpeedTransport:
    """A robot that always reports v = 0.1 m/s straight ahead (no wire at all)."""

    name = "toy"
    log_name = "toy.log"

    def __init__(self):
        self.closed = 0

    def open(self, spec, *, record, replay):
        outer = self

        class Handle:
            def close(self):
                outer.closed += 1
        return Handle()

    def add(self, w, iface):
        b = w.builder
        v = float(w.options.get("toy_speed", 0.1))
        z_v = b.AddNamedSystem("toy_z_v", ConstantVectorSource([v, 0.0, 0.0, 0.0]))
        u = b.AddNamedSystem("toy_u", ConstantVectorSource([0.0, 0.0]))
        wheels = b.AddNamedSystem("toy_wheels", ConstantVectorSource([v, v]))
        w.offer("sensors", z_v=z_v.get_output_port(), u=u.get_output_port(),
                z_enc=wheels.get_output_port(), wheel_speed=wheels.get_output_port())


@pytest.fixture
def toy():
    t = ST.register_transport(ConstantSpeedTransport())
    yield t
    del ST.TRANSPORTS["toy"]


def scenario():
    sc = Scenario(name="toy", duration=2.0, global_sensor="none")
    sc.trigger.kind = "none"
    return sc


def test_toy_transport_runs_a_station_diagram(toy):
    sc = scenario()
    x0_before = list(sc.robot.x0)
    with ST.build_hil(sc, links={"toy": "anything"}) as station:
        assert set(station.interfaces) == {"toy"}
        sim = Simulator(station.diagram)
        sim.Initialize()
        sim.AdvanceTo(2.0)
        res = ST._collect(station, sim.get_context(), None, {})
    assert toy.closed == 1                                   # closed by the with block
    assert sc.robot.x0 == x0_before                          # the caller's scenario is untouched
    e = res.estimate
    moved = math.hypot(*(e[-1, :2] - e[0, :2]))
    # z_v = 0.1 m/s fused every 50 ms: the velocity estimate converges to it from 0, so the
    # pose moves a little less than 0.1 m/s x 2 s (0.175 m)
    assert math.hypot(e[-1, 3], e[-1, 4]) == pytest.approx(0.1, rel=0.02)
    assert 0.15 <= moved <= 0.2
    assert res.logs["stats"][-1][1] == 0                     # no z_v rejected
    assert np.all(np.isfinite(e))


def test_unknown_transport_and_missing_sensors_are_clear_errors(toy):
    with pytest.raises(ValueError, match="no transport 'carrier_pigeon'"):
        ST.build_hil(scenario(), links={"carrier_pigeon": 1})
    with pytest.raises(ValueError, match="offers the robot's sensors"):
        ST.build_hil(scenario())
    with pytest.raises(ValueError, match="setpoints need"):
        ST.build_hil(scenario(), links={"toy": 1}, setpoints=True)
    assert toy.closed == 1                    # the link opened before the error was closed


def test_shipped_transports_are_registered():
    assert {"can", "mavlink"} <= set(ST.TRANSPORTS)
    assert ST.TRANSPORTS["can"].log_name == "can.asc"
    assert ST.TRANSPORTS["mavlink"].log_name == "mavlink.tlog"


def test_station_navigator_uses_the_scenarios_speed_scaled_lookahead(toy):
    """The HIL station's path follower gets the same look-ahead as ``evloc run``'s:
    max(navigation.lookahead, navigation.lookahead_time * speed)."""
    for speed, lookahead_time, want in ((0.28, 1.07, 0.2996), (0.14, 1.07, 0.15), (0.28, 0.0, 0.15)):
        sc = scenario()
        sc.navigation.speed, sc.navigation.lookahead_time = speed, lookahead_time
        with ST.build_hil(sc, links={"toy": "anything"}) as station:
            assert station.systems["control"].lookahead == pytest.approx(want, abs=1e-12)
