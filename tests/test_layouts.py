"""Named vector layouts (evloc_drake.layouts) and the registries (evloc_drake.registry)."""
import numpy as np
import pytest

from evloc_drake.layouts import Layout
from evloc_drake.registry import Registry
from evloc_drake.scenarios.config import ConfigError
from evloc_drake.systems import ports


def test_layout_indices_spans_and_views():
    L = Layout("Demo", ("a", "b", "c", "d"))
    assert (L.a, L.d, L.size, len(L), list(L)) == (0, 3, 4, 4, ["a", "b", "c", "d"])
    v = np.arange(4.0)
    np.testing.assert_array_equal(v[L.span("b", "c")], [1.0, 2.0])
    view = L.view(v)
    assert view.c == 2.0
    view.c = 7.0                                   # a namedview writes through to the array
    assert v[2] == 7.0
    np.testing.assert_array_equal(L.zeros(), np.zeros(4))
    with pytest.raises(ValueError, match="Demo has no field 'e'; fields: a, b, c, d"):
        L.index("e")
    with pytest.raises(ValueError, match="duplicate"):
        Layout("Bad", ("a", "a"))
    with pytest.raises(ValueError, match="reserved"):
        Layout("Bad", ("x", "size"))


def test_port_layouts_have_the_documented_slots():
    assert ports.REPLY.fields == ("seq", "x", "y", "theta", "T_cam", "T_ss", "t_reply", "R_xx", "R_yy", "R_tt",
                                  "n_sat", "vx_e", "vy_e", "x_ev", "y_ev", "valid", "t_capture", "T_age", "T_hold")
    assert ports.REPLY_SIZE == 19 and ports.REPLY_FIELDS == ports.REPLY.fields
    assert ports.FILTER_STATS.fields[-2:] == ("gated", "reinit")
    assert (ports.FILTER_STATS.rejected_z_v, ports.FILTER_STATS.global_corrections) == (1, 4)
    assert (ports.LINK_STATS.requests, ports.LINK_STATS.bytes) == (0, 3)
    assert (ports.POSE_VELOCITY.vx_W, ports.GPS_FIX.t_fix, ports.CAMERA_FRAME.T_cam) == (3, 8, 3)


def test_registry_refuses_duplicates_and_names_the_allowed_keys():
    r = Registry("thing.kind")
    r.register("a", 1)
    r.register("b", 2)
    with pytest.raises(ValueError, match="already registered"):
        r.register("a", 3)
    assert r.register("a", 3, replace=True) == 3 and r.lookup("a") == 3
    with pytest.raises(ConfigError, match=r"thing.kind = 'c' is not allowed; allowed values: a, b"):
        r.lookup("c")
    r.unregister("a")
    assert list(r) == ["b"]
