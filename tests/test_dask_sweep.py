"""`evloc sweep --scheduler ADDRESS` on a Dask LocalCluster bound to 127.0.0.1 (started and closed here)."""
import json
import math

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


def test_one_sweep_table_known_answer():
    """cli's and coop's sweep tables are metrics.sweep_table: means, sds and Spearman by hand."""
    import numpy as np
    from evloc_drake.analysis import metrics
    from evloc_drake.scenarios import coop
    values = [1.0, 2.0]
    results = [("p=1.0", 1, dict(error_pct=1.0, global_queries=10, rmse=0.1)),
               ("p=1.0", 2, dict(error_pct=3.0, global_queries=20, rmse=0.3)),
               ("p=2.0", 1, dict(error_pct=5.0, global_queries=4, rmse=0.5))]
    t = cli.sweep_table(values, 2, results, "p")
    assert t["error_mean"] == [2.0, 5.0] and t["error_std"] == [1.0, 0.0]
    assert t["queries_mean"] == [15.0, 4.0] and t["rmse_mean"] == pytest.approx([0.2, 0.5])
    assert t["rho_queries"] == pytest.approx(-1.0) and t["rho_error"] == pytest.approx(1.0)
    nan = float("nan")      # no NEES in these runs
    assert t["text"].splitlines()[2] == (f"{1.0:>10g}  {2.0:9.3f}  {1.0:7.3f}  {15.0:9.1f}  {5.0:7.1f}  {0.2:8.4f}"
                                         f"  {nan:8.2f}  {nan:7.3f}")
    rows = [dict(value=v, TPy=tp, messages=m, max_quarter_ratio=q, nees=2.0,
                 quarter_means=np.array([[1.0], [1.0], [1.0], [q4]]))
            for v, tp, m, q, q4 in [(1.0, 0.1, 100, 1.1, 1.2), (1.0, 0.3, 300, 1.4, 0.8), (2.0, 0.5, 50, 1.0, 1.0)]]
    c = coop.sweep_table("p", values, 2, rows)
    assert c["cov_mean"] == pytest.approx([0.2, 0.5]) and c["msgs_mean"] == [200.0, 50.0]
    assert c["max_quarter_ratio"] == [1.4, 1.0] and c["ensemble_quarter_ratio"] == pytest.approx([1.0, 1.0])
    assert c["monotone_messages"] and c["monotone_covariance"]
    # ties get average ranks: (1, 2, 2) against (1, 2, 3) is rho = sqrt(3)/2, not 1
    assert metrics.spearman_rho([1, 2, 2], [1, 2, 3]) == pytest.approx(math.sqrt(3) / 2)
