# Thesis §11.2 / Fig. 11.9: 10 robots, constant speed + Braitenberg avoidance of walls and robots, 46 min,
# R1 and R6 advanced (global pose, P = 0).  ECLA; sweep R_A,lim from 0.2 to 7 (A_Ri = 0.9136 m^2).
#   evloc run diagrams/coop10_braitenberg.yaml --out out/coop10
#   evloc sweep diagrams/coop10_braitenberg.yaml --out out/coop10_sweep      (values/seeds below)
# Arena, speeds, D_r, C_r, noise and Braitenberg parameters are our choices (the thesis gives none):
# see evloc_drake/scenarios/coop.py and evloc_drake/models/group.py.
#
# Noise: gyro-aided heading, a_w |w| + b_w = 0.02|w| + 0.01 rad/s/sqrt(Hz) (the NXT gyro of
# models/sensors.py), where coop5 uses encoder-level 0.1|w| + 0.035.  A Braitenberg robot turns all the
# time; with the encoder-level noise it lost its heading in a 90-150 s no-contact gap (sigma_theta > 1 rad,
# covariance ~t^3, ECLA 0.2: RMSE 0.94 m, NEES 75) and TP_y was 0.155 -> 0.382 m^2, 2-7x the thesis's.
#
# Measured (evloc sweep, seeds 1-3): TP_y 0.0280 -> 0.1663 m^2 (thesis Fig. 11.9: 0.0204 -> 0.1262) and
# T.M. 21931 -> 1916 (thesis 158265 -> 4904) from R_A,lim 0.2 to 7, both monotone (Spearman -1 / +1).
# Divergence: benchmarks/coop_long_run.py runs this diagram for 6 h (numbers in the README).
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
  noise: {a_v: 0.2, b_v: 0.01, a_w: 0.02, b_w: 0.01, sigma_rho: 0.05, sigma_phi: 0.02}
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
  # beyond the thesis: Luft et al.'s fusion through the network (estimation/luft_exchange.py), at the sweep's
  # ends; the sweep itself with it: evloc sweep diagrams/coop10_braitenberg.yaml --set coop.fusion=luft
  - {label: TCLA-luft, set: [coop.method=tcla, coop.fusion=luft]}
  - {label: "ECLA-luft 0.2", set: [coop.fusion=luft, coop.ra_lim=0.2]}
  - {label: "ECLA-luft 7", set: [coop.fusion=luft, coop.ra_lim=7.0]}
sweep:
  param: coop.ra_lim
  values: [0.2, 0.5, 1.0, 2.0, 3.73, 5.0, 7.0]
  seeds: 3
