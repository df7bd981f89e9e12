"""``kind: mrclam`` diagram files (scenarios/mrclam_config.py): diagrams/mrclam6.yaml, its rows and
overrides, bad input (one line, exit 2; unknown landmarks refused and counted), and ``evloc run`` on the
real data set (``$EVLOC_DATA`` or shared/data walking up; with ``CI`` set the tests fail if it is missing)."""

import json
import os
from pathlib import Path

import pytest

from evloc_drake import cli
from evloc_drake.data import mrclam as mc
from evloc_drake.scenarios import mrclam_config as mcf
from evloc_drake.validation import ConfigError
from test_luft_replay import _write   # tests/ is on sys.path (rootdir without __init__.py)

DIAGRAM = Path(__file__).resolve().parent.parent / "diagrams" / "mrclam6.yaml"


def test_shipped_file_rows_and_overrides():
    exp = mcf.load_mrclam_experiment(DIAGRAM)
    assert exp.data == mcf.DEFAULT_DATA == "../shared/data/mrclam/MRCLAM_Dataset6"
    rows = mcf.mrclam_rows(exp)
    assert [label for label, _ in rows] == ["DR", "TCLA", "ECLA"]
    assert [r.method for _, r in rows] == ["dr", "tcla", "ecla"]
    assert all(r.advanced == [1] and not r.landmarks and r.fusion == "luft" for _, r in rows)
    lm = mcf.mrclam_rows(exp, ["landmarks=true", "advanced=[]"])
    assert all(r.landmarks and r.advanced == [] and r.fusion == "luft" for _, r in lm)
    assert mcf.mrclam_rows(exp, ["method=tcla"])[0][0] == "DR [method=tcla]"   # a row's own setting replaced
    cfg = mcf.replay_config(rows[2][1])
    assert cfg.ra_lim == pytest.approx(4.484, abs=1e-3)    # 9 pi 0.12^2 / (pi 0.17^2), from the priors
    assert cfg.duration == float("inf") and cfg.advanced == (1,)
    net = mcf.mrclam_rows(exp, ["ra_lim=8", "fusion=kf", "network.latency=0.1", "network.retries=2"])[2][1]
    assert mcf.uses_network(net) and mcf.replay_config(net).ra_lim == 8.0 and mcf.replay_config(net).retries == 2


@pytest.mark.parametrize("sets, match", [
    (["landmarks=true", "fusion=kf"], "landmarks = true needs fusion = luft"),
    (["advanced=[7]"], r"advanced = \[7\] is not allowed"),
    (["advanced=[]"], "advanced = \\[\\] is not allowed without landmarks"),
    (["network.loss=0.3"], "need fusion = kf or ci"),
    (["network.loss=1.5", "fusion=kf"], r"network.loss = 1.5 is out of range"),
    (["fusion=ekf"], "fusion = 'ekf' is not allowed"),
    (["titel=x"], "titel is not a known field"),
    (["message_budget_per_min=-1"], r"message_budget_per_min = -1.0 is out of range"),
    (["message_budget_per_min=7000"], "more than one message per robot per step"),
])
def test_bad_overrides_name_the_field(sets, match):
    exp = mcf.load_mrclam_experiment(DIAGRAM)
    with pytest.raises(ConfigError, match=match):
        mcf.mrclam_rows(exp, sets)


def test_data_folder_that_is_not_a_data_set_exits_2_with_one_line(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    for bad, says in ((tmp_path / "empty", "is not an MRCLAM data set: missing Barcodes.dat"),
                      (tmp_path / "nowhere", "no such folder")):
        rc = cli.main(["run", str(DIAGRAM), "--set", f"data={bad}", "--out", str(tmp_path / "out")])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and err[0].startswith("evloc: configuration error: data = ")
        assert says in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "out" / "results.json").exists()


def test_unknown_landmark_refused_and_counted_the_rest_go_on(tmp_path, capsys):
    """Synthetic data set: subject 7 has a barcode but no surveyed position; every robot sees it once.
    Those 5 observations are refused and counted (results.json ``refused``), the landmark mode goes on:
    the landmark observations cut the 10 % odometry error to a third (dead reckoning alone: a ramp to
    0.4 m, RMSE 0.23 m; measured with landmarks DR 0.079 m, TCLA 0.090 m with the camera as the shared-error
    channel of estimation.landmark_fusion; 0.080 and 0.065 before, with a channel per landmark)."""
    (tmp_path / "d").mkdir()
    data = _write(tmp_path / "d", v_odo=0.11)
    f = tmp_path / "syn.yaml"
    f.write_text(f"kind: mrclam\ntitle: synthetic\ndata: {data}\nlandmarks: true\nadvanced: []\n"
                 "variants:\n  - {label: DR, set: [method=dr]}\n  - {label: TCLA, set: [method=tcla]}\n")
    rc = cli.main(["run", str(f), "--out", str(tmp_path / "out"), "--jobs", "1"])
    assert rc == 0, capsys.readouterr().err
    rows = json.loads((tmp_path / "out" / "results.json").read_text())
    assert [r["label"] for r in rows] == ["DR", "TCLA"]
    for r in rows:
        assert r["refused"]["unknown_landmark"] == 5
        assert r["evaluated"] == [1, 2, 3, 4, 5]
    assert rows[0]["rmse"] == pytest.approx(0.079, rel=0.1) and rows[1]["rmse"] == pytest.approx(0.090, rel=0.1)
    assert rows[0]["messages"] == 0 and rows[1]["messages"] > 0 and rows[1]["percent_of_reference"] == 100.0


DATA = mc.find_data_dir()
real = pytest.mark.skipif(DATA is None and not os.environ.get("CI"),
                          reason="MRCLAM_Dataset6 not found (set EVLOC_DATA or place shared/data beside the repo)")


@real
def test_evloc_run_mrclam6_first_60_s(tmp_path):
    """The shipped file on the real data, first 60 s.  Measured: DR 0.376 m, TCLA 0.104 m (NEES 1.81,
    1284 messages), ECLA 0.189 m at 70 messages (5.5 % of TCLA's); with ``--set fusion=kf`` TCLA 0.097 m
    NEES 9.1 (the thesis fusion double counts).  Tolerances 5 % on RMSE, exact message counts
    (deterministic).  (Before the speed-scale correction and noise of luft_replay.mrclam_luft_odometry:
    DR 0.406, TCLA 0.122 NEES 2.98, ECLA 0.222 at 60.)"""
    assert DATA is not None, "MRCLAM_Dataset6 not found and CI is set"
    out = tmp_path / "out"
    assert cli.main(["run", str(DIAGRAM), "--set", "duration=60", "--set", f"data={DATA}", "--out", str(out)]) == 0
    rows = {r["label"]: r for r in json.loads((out / "results.json").read_text())}
    assert list(rows) == ["DR", "TCLA", "ECLA"]
    for r in rows.values():
        assert {"label", "rmse", "messages", "nees"} <= set(r) and r["span_s"] == pytest.approx(60.0, abs=0.06)
    assert rows["DR"]["rmse"] == pytest.approx(0.376, rel=0.05) and rows["DR"]["messages"] == 0
    assert rows["TCLA"]["rmse"] == pytest.approx(0.104, rel=0.05) and rows["TCLA"]["messages"] == 1284
    assert rows["TCLA"]["nees"] == pytest.approx(1.81, rel=0.05)
    assert rows["ECLA"]["rmse"] == pytest.approx(0.189, rel=0.05) and rows["ECLA"]["messages"] == 70
    assert rows["ECLA"]["percent_of_reference"] == pytest.approx(100 * 70 / 1284)
    assert cli.main(["run", str(DIAGRAM), "--set", "duration=60", "--set", "fusion=kf", "--out", str(out)]) == 0
    kf = {r["label"]: r for r in json.loads((out / "results.json").read_text())}
    assert kf["TCLA"]["rmse"] == pytest.approx(0.097, rel=0.05) and kf["TCLA"]["nees"] > 6


@real
def test_evloc_run_mrclam6_landmark_mode_no_advanced_robot(tmp_path):
    """``--set landmarks=true --set advanced=[]``: every robot evaluated, landmark observations fused.
    First 60 s, measured: DR 0.273 m, TCLA 0.114 m, ECLA 0.185 m at 50 messages (3.9 % of TCLA's); before
    the landmark camera model of estimation.landmark_fusion: 0.285, 0.151 and 0.179 m at 50."""
    out = tmp_path / "out"
    argv = ["run", str(DIAGRAM), "--set", "duration=60", "--set", "landmarks=true", "--set", "advanced=[]"]
    assert cli.main(argv + ["--set", "fusion=kf", "--out", str(out)]) == 2      # landmarks need luft
    assert cli.main(argv + ["--out", str(out)]) == 0
    rows = {r["label"]: r for r in json.loads((out / "results.json").read_text())}
    assert all(r["evaluated"] == [1, 2, 3, 4, 5] and r["settings"]["landmarks"] for r in rows.values())
    assert rows["DR"]["rmse"] == pytest.approx(0.273, rel=0.05)
    assert rows["TCLA"]["rmse"] == pytest.approx(0.114, rel=0.05)
    assert rows["ECLA"]["rmse"] == pytest.approx(0.185, rel=0.05) and rows["ECLA"]["messages"] == 50


@real
def test_group_budget_with_the_luft_fusion_on_mrclam6(tmp_path, capsys):
    """``--set message_budget_per_min=B`` with the default fusion (luft): one shared R_A,lim adapted to B
    messages sent per minute, never more than floor(B) in any 60 s.  First 300 s, measured: at B = 20 it sends
    94 (18.8 per min, -6 %: the hard window takes no catch-up) with at most 20 in 60 s (RMSE 0.251 m, NEES
    1.34), where the fixed limit of the priors sends 291 (58 per min; 0.234 m); the TCLA row has no budget."""
    assert DATA is not None, "MRCLAM_Dataset6 not found and CI is set"
    out = tmp_path / "out"
    argv = ["run", str(DIAGRAM), "--set", "duration=300", "--set", f"data={DATA}", "--out", str(out)]
    assert cli.main(argv + ["--set", "message_budget_per_min=20"]) == 0
    rows = {r["label"]: r for r in json.loads((out / "results.json").read_text())}
    assert list(rows) == ["DR [no budget]", "TCLA [no budget]", "ECLA"]
    b = rows["ECLA"]["budget"]
    assert b["most_in_60s"] <= 20 and 0.85 * 20 <= b["sent_per_min"] <= 20.0
    assert rows["ECLA"]["rmse"] == pytest.approx(0.251, rel=0.1) and rows["ECLA"]["nees"] == pytest.approx(1.34, rel=0.15)
    assert "ECLA: group budget 20/min: " in capsys.readouterr().out
    assert cli.main(argv + ["--set", "method=ecla"]) == 0                     # the fixed limit breaks it
    fixed = json.loads((out / "results.json").read_text())[0]
    assert fixed["budget"] == {} and fixed["messages"] / 2 / 5.0 > 40.0
    assert cli.main(argv + ["--set", "message_budget_per_min=1e5"]) == 2     # > one message per robot per step
