# Thesis §11.1 / Table 11.1: 5 robots, linear cyclic trajectories, 20 min, R1 advanced (global pose, P = 0).
# Three robots start on the left and two on the right, on parallel lines 1 m apart; neighbours on adjacent
# lines (D_r = 1.5 m) meet around mid-path.  TCLA vs ECLA at R_A,lim = 3.73, 5.6, 11.2 (A_Ri = 0.9136 m^2).
#   evloc run diagrams/coop5_linear.yaml --out out/coop5
# Arena, speeds, D_r, C_r and noise are our choices (the thesis gives none): see evloc_drake/scenarios/coop.py.
kind: coop
title: "5 robots, linear cyclic trajectories, 20 min: TCLA vs ECLA (thesis Table 11.1)"
reference: TCLA
scenario:
  name: coop5_linear
  duration: 1200.0
  Ts: 0.05
  seed: 1
  arena: 12.0
  detection_range: 1.5
  log_period: 0.1
  snapshot_times: [5.0, 30.0, 60.0, 120.0]
  behaviour: {kind: linear, speed: 0.15}
  noise: {a_v: 0.2, b_v: 0.01, a_w: 0.1, b_w: 0.035, sigma_rho: 0.05, sigma_phi: 0.02}
  network: {comm_range: 3.0, latency: 0.02, loss: 0.0, reply_timeout: 0.5, max_age: 1.0}
  coop: {method: ecla, fusion: kf, ra_lim: 3.73, robot_area: 0.9136, best_only: true}
  robots:
    - {x0: [1.5, 6.0, 0.0], goal: [10.5, 6.0], speed: 0.15, advanced: true}
    - {x0: [10.5, 5.0, 3.14159], goal: [1.5, 5.0], speed: 0.14}
    - {x0: [1.5, 4.0, 0.0], goal: [10.5, 4.0], speed: 0.16}
    - {x0: [10.5, 7.0, 3.14159], goal: [1.5, 7.0], speed: 0.13}
    - {x0: [1.5, 8.0, 0.0], goal: [10.5, 8.0], speed: 0.145}
variants:
  - {label: TCLA, set: [coop.method=tcla]}
  - {label: "ECLA 3.73", set: [coop.method=ecla, coop.ra_lim=3.73]}
  - {label: "ECLA 5.6", set: [coop.method=ecla, coop.ra_lim=5.6]}
  - {label: "ECLA 11.2", set: [coop.method=ecla, coop.ra_lim=11.2]}
  # CI does not double-count, so a poor neighbour leaves R_A above the limit: a 5-s hold-off between
  # the exchanges a robot initiates keeps it from re-requesting at every round trip (beyond the thesis)
  - {label: "ECLA-CI 3.73", set: [coop.method=ecla, coop.fusion=ci, coop.ra_lim=3.73, coop.min_request_interval=5.0]}
sweep:
  param: coop.ra_lim
  values: [3.73, 5.6, 11.2]
  seeds: 1
