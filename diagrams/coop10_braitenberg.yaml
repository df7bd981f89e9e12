# Thesis §11.2 / Fig. 11.9: 10 robots, constant speed + Braitenberg avoidance of walls and robots, 46 min,
# R1 and R6 advanced (global pose, P = 0).  ECLA; sweep R_A,lim from 0.2 to 7 (A_Ri = 0.9136 m^2).
#   evloc run diagrams/coop10_braitenberg.yaml --out out/coop10
#   evloc sweep diagrams/coop10_braitenberg.yaml --out out/coop10_sweep      (values/seeds below)
# Arena, speeds, D_r, C_r, noise and Braitenberg parameters are our choices (the thesis gives none):
# see evloc_drake/scenarios/coop.py and evloc_drake/models/group.py.
#
# Measured (sweep below, seeds 1-3): messages fall and TP_y rises monotonically with R_A,lim, but the
# worst last/second-quarter covariance ratio is 2.2-8.1 at R_A,lim 0.2 and 1.5-3.2 at 7.  Cause: a lone
# robot's heading-driven covariance grows ~t^3 (trace 4-17 m^2 after the 90-150 s no-contact gaps that
# Braitenberg wandering produces several times per run, although each robot is within D_r of someone
# 40-57 % of the time), so a quarter's mean is set by its longest gap.  Tried and not adopted: D_r = 2 m
# (worst ratio 17 at 0.2: the floor drops more than the gaps shrink), wander_sigma 0.8 / tau 10 s (18).
# The coop5 opportunistic exchange (coop.opportunistic_fraction, default 0 = off) is not used here: with
# f = 0.1 (seeds 1-2, R_A,lim 0.2 / 1 / 3.73 / 7) messages are 2.2-3.2x higher (mean 64589 / 32684 / 18950 /
# 14460, f = 0: 29640 / 11794 / 6088 / 4514), TP_y falls (0.157 / 0.174 / 0.197 / 0.212, f = 0: 0.165 / 0.198
# / 0.299 / 0.401; still monotone) but the worst quarter ratio does not improve (9.6 / 9.4 / 6.1 / 5.4, f = 0:
# 8.1 / 5.3 / 3.6 / 3.2): here the ratio is set by the no-contact gaps, which no exchange rule can shorten.
kind: coop
title: "10 robots, Braitenberg, 46 min: ECLA accuracy-bandwidth trade-off (thesis Fig. 11.9)"
scenario:
  name: coop10_braitenberg
  duration: 2760.0
  Ts: 0.05
  seed: 1
  arena: 10.0
  detection_range: 1.5
  log_period: 0.25
  snapshot_times: [5.0, 60.0, 300.0, 1080.0]
  behaviour: {kind: braitenberg, speed: 0.15, sensor_range: 1.0, gain: 2.5, w_max: 1.5, body_radius: 0.15,
              wander_sigma: 0.3, wander_tau: 3.0}
  noise: {a_v: 0.2, b_v: 0.01, a_w: 0.1, b_w: 0.035, sigma_rho: 0.05, sigma_phi: 0.02}
  network: {comm_range: 3.0, latency: 0.02, loss: 0.0, reply_timeout: 0.5, max_age: 1.0}
  coop: {method: ecla, fusion: kf, ra_lim: 3.73, robot_area: 0.9136, best_only: true}
  robots:
    - {x0: [2.0, 2.0, 0.3], advanced: true}
    - {x0: [5.0, 2.0, 1.9]}
    - {x0: [8.0, 2.0, 2.6]}
    - {x0: [2.0, 5.0, -0.7]}
    - {x0: [5.0, 5.0, 0.9]}
    - {x0: [8.0, 5.0, -2.2], advanced: true}
    - {x0: [2.0, 8.0, -1.2]}
    - {x0: [5.0, 8.0, 3.0]}
    - {x0: [8.0, 8.0, -2.8]}
    - {x0: [3.5, 6.5, 0.0]}
variants:
  - {label: "ECLA 3.73", set: [coop.ra_lim=3.73]}
sweep:
  param: coop.ra_lim
  values: [0.2, 0.5, 1.0, 2.0, 3.73, 5.0, 7.0]
  seeds: 3
