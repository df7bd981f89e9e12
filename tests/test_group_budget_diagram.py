"""The group message budget in the Drake group diagram (``coop.message_budget_per_min``, issue 13): one
R_A,lim shared by the ECLA agents of ``diagrams/coop5_linear.yaml``, adapted by
:class:`~evloc_drake.estimation.budget.GroupBudget` so the group's messages (every kind, counted once when
sent) meet the budget; its configuration's refusals; its state copied with the diagram's state."""
import math

import numpy as np
import pytest

from evloc_drake.estimation.budget import GroupBudget
from evloc_drake.scenarios.coop.config import apply_coop_overrides, load_coop_experiment
from evloc_drake.validation import ConfigError

COOP5 = "diagrams/coop5_linear.yaml"


def messages_per_min(overrides):
    """(messages per minute over the run, the most in any 60 s window, the non-advanced robots' RMSE)."""
    from evloc_drake.scenarios.coop.run import run_coop
    sc = apply_coop_overrides(load_coop_experiment(COOP5).scenario, overrides)
    r = run_coop(sc, keep_entries=True)
    tx = np.sort(r.entries[r.entries[:, 2] == 0, 0])           # every message sent (direction tx)
    assert tx.size == r.sent.sum()
    ends = np.arange(60.0, sc.duration + 1e-9, 1.0)
    window = np.searchsorted(tx, ends, side="right") - np.searchsorted(tx, ends - 60.0, side="right")
    err = np.hypot(*(r.est[..., :2] - r.truth[..., :2]).transpose(2, 0, 1))
    return 60.0 * tx.size / sc.duration, int(window.max()), float(np.sqrt(np.mean(err[:, ~r.advanced] ** 2)))


def test_coop5_group_budget_is_met_within_10_percent():
    """coop5 (ECLA, R_A,lim 3.73 sends ~34 messages per minute), 600 s with a shared budget of 20 per minute:
    the group sends 20 / min to 10 % (measured 19.6 over 1200 s), well below the fixed limit's rate, and
    the estimate stays bounded (RMSE < 3 m in a 12-m arena)."""
    per_min, _, rmse = messages_per_min(["duration=600", "coop.message_budget_per_min=20"])
    assert per_min == pytest.approx(20.0, rel=0.10), per_min
    assert rmse < 3.0


def test_group_budget_refusals_name_the_field():
    exp = load_coop_experiment(COOP5)
    for bad, match in ((["coop.message_budget_per_min=-1"], "message_budget_per_min"),
                       (["coop.message_budget_per_min=nan"], "message_budget_per_min"),
                       (["coop.message_budget_per_min=100000"], "more than one message per robot per step")):
        with pytest.raises(ConfigError, match=match):
            apply_coop_overrides(exp.scenario, bad)
    assert apply_coop_overrides(exp.scenario, ["coop.message_budget_per_min=0"]).coop.message_budget_per_min == 0


def test_a_budget_set_on_the_file_reaches_the_ecla_rows_and_the_tcla_row_says_it_has_none():
    """``evloc run diagrams/coop5_linear.yaml --set coop.message_budget_per_min=30``: every ECLA variant
    gets the budget in its GroupSpec; the TCLA rows run without one and their label says so."""
    from evloc_drake.scenarios.coop.config import coop_variants
    from evloc_drake.scenarios.coop.diagram import make_spec
    runs = coop_variants(load_coop_experiment(COOP5), ["coop.message_budget_per_min=30"])
    for label, sc in runs:
        spec = make_spec(sc)
        if sc.coop.method == "ecla":
            assert spec.message_budget_per_min == 30 and "no message budget" not in label
        else:
            assert spec.message_budget_per_min == 0 and label.endswith("[no message budget: tcla has no event]")
    assert {sc.coop.method for _, sc in runs} == {"ecla", "tcla"}


def test_group_budget_copy_is_independent():
    """The diagram clones its abstract state each step: a copy's spending must not reach the original."""
    gb = GroupBudget(12.0)
    gb.spend(0.0, 2)
    c = gb.copy()
    c.spend(1.0, 3)
    assert (gb.sent, len(gb.stamps)) == (2, 2)
    assert (c.sent, len(c.stamps)) == (5, 5)
    assert gb.ra_lim(30.0) != c.ra_lim(30.0)                  # different debts, different limits
