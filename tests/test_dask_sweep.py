"""`evloc sweep --scheduler ADDRESS` on a Dask LocalCluster bound to 127.0.0.1 (started and closed here)."""
import json

import pytest

distributed = pytest.importorskip("distributed")

from evloc_drake import cli  # noqa: E402


@pytest.fixture(scope="module")
def scheduler():
    cluster = distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                       protocol="tcp://", host="127.0.0.1", dashboard_address=None)
    try:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        yield cluster.scheduler_address
    finally:
        cluster.close()


def test_single_robot_sweep_on_dask(scheduler, tmp_path, capsys):
    rc = cli.main(["sweep", "ra_lim_sweep_3min.yaml", "--values", "0.25", "2", "--seeds", "1",
                   "--set", "duration=30", "--scheduler", scheduler, "--out", str(tmp_path)])
    assert rc == 0
    res = json.loads((tmp_path / "sweep.json").read_text())
    assert res["values"] == [0.25, 2.0]
    q = res["queries_mean"]
    assert q[0] > q[1]            # a lower R_A,lim asks the camera more often
    assert (tmp_path / "sweep.png").exists()


def test_coop_sweep_on_dask(scheduler, tmp_path):
    rc = cli.main(["sweep", "coop5_linear.yaml", "--param", "coop.ra_lim", "--values", "3.73", "11.2",
                   "--seeds", "1", "--set", "duration=60", "--scheduler", scheduler, "--out", str(tmp_path)])
    assert rc == 0
    assert any(p.suffix == ".png" for p in tmp_path.iterdir())
