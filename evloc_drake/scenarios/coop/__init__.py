"""Cooperative group scenarios (thesis ch. 11): ``kind: coop`` diagram files.

- :mod:`.config` -- the typed configuration (:class:`CoopScenario`, :class:`CoopExperiment`), its checks
  and variants;
- :mod:`.diagram` -- the three-system diagram of :mod:`evloc_drake.systems.group`;
- :mod:`.tables` -- :class:`CoopResult` (per-robot time-averaged P_x, 3sigma area ``9 pi sqrt(det P_xy)``,
  messages sent + received, principle 12; the group row of Table 11.1), the tables and the sweep table;
- :mod:`.run` -- :func:`run_coop` and the ``evloc run`` / ``evloc sweep`` entry points.

The coop figures are in :mod:`evloc_drake.analysis.plots` (``coop_*``).  This package re-exports the
names below, so ``from evloc_drake.scenarios import coop; coop.run_coop(...)`` works.
"""
from evloc_drake.scenarios.coop.config import (CoopBehaviour, CoopExperiment, CoopFault, CoopMethod, CoopNetwork,
                                               CoopNoise, CoopRobot, CoopScenario, apply_coop_overrides,
                                               coop_variants, load_coop_experiment, parse_coop_experiment,
                                               validate_coop)
from evloc_drake.scenarios.coop.diagram import build_coop_diagram, make_spec
from evloc_drake.scenarios.coop.run import run_coop, run_coop_file, sweep_coop_file, sweep_items
from evloc_drake.scenarios.coop.tables import (CoopResult, compare_lines, ensemble_quarter_ratio,
                                               format_coop_table, sweep_table)

__all__ = ["CoopBehaviour", "CoopExperiment", "CoopFault", "CoopMethod", "CoopNetwork", "CoopNoise", "CoopRobot",
           "CoopScenario", "apply_coop_overrides", "coop_variants", "load_coop_experiment", "parse_coop_experiment",
           "validate_coop", "build_coop_diagram", "make_spec", "run_coop", "run_coop_file", "sweep_coop_file",
           "sweep_items", "CoopResult", "compare_lines", "ensemble_quarter_ratio", "format_coop_table", "sweep_table"]
