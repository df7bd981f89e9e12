# Thesis §11.1 / Table 11.1: 5 robots, linear cyclic trajectories, 20 min, R1 advanced (global pose, P = 0).
# Three robots start on the left and two on the right, on parallel lines 1 m apart; neighbours on adjacent
# lines (D_r = 1.5 m) meet around mid-path.  TCLA vs ECLA at R_A,lim = 3.73, 5.6, 11.2 (A_Ri = 0.9136 m^2).
#   evloc run diagrams/coop5_linear.yaml --out out/coop5
# Arena, speeds, D_r, C_r and noise are our choices (the thesis gives none): see evloc_drake/scenarios/coop.py.
#
# One common period.  Speeds differ slightly (0.13-0.16 m/s, "similar across robots", thesis §11.1), and
# each robot's segment length is chosen so that length / speed = 60 s for all of them (R1 9 m at 0.15,
# R2 8.4 m at 0.14, R3 9.6 m at 0.16, R4 7.8 m at 0.13, R5 8.7 m at 0.145): every robot turns round after
# the same time, so the encounter pattern (who meets whom, where, in what order) repeats every cycle
# (~125 s) instead of drifting.  With equal 9-m segments and these speeds the relative phases drifted by a
# whole cycle over 20 min; R3 and R5 (two lines from R1, informed only through R2/R4) then spent minutes
# without a well-informed neighbour and the last/second-quarter covariance ratio was a matter of phase:
# 1.55 (ECLA 5.6), 2.01 (ECLA 11.2).  With the common period (seed 1): <= 1.21 for TCLA and every ECLA-KF
# limit, 0.82 for ECLA-CI.  Seeds 2 and 3: TCLA 1.09 / 1.10 and ECLA-CI 1.07 / 1.07 still pass, ECLA-KF
# with f = 0 (below) does not (1.78-2.08; R3 on seed 2, R2 on seed 3: it can cross its better-informed
# neighbour with R_A below R_A,lim and then wait a cycle).
# Lines 0.7 m apart (all robots within D_r of R1) were tried and were worse (ratio 6.5 for TCLA);
# the new-neighbour event E4 was tried and did not help (ratios 1.6-2.7, 2x the messages).
# opportunistic_fraction f = 0.1 (beyond Alg. 14; 0 = off, the thesis's ECLA): while R_A > f * R_A,lim, a
# neighbour that came into D_r and has not been exchanged with in this encounter triggers one exchange (at
# most one per encounter; E2 above R_A,lim unchanged).  It removes the skipped crossings.  Seeds 1/2/3:
# worst quarter ratio <= 1.25 for every variant (ECLA 3.73: 1.20 / 1.01 / 1.15; f = 0: 1.21 / 1.81 / 1.80);
# ECLA 3.73 at 1.8-2.0 % of TCLA's messages (f = 0: 0.9 %), group P_x 1.23-1.28x TCLA (f = 0: 1.85-2.98x).
# f = 0.25-0.5 fixes ECLA 3.73 but not 5.6 / 11.2 on seed 3 (1.79); f = 0.7 not even 3.73 on seed 2 (1.79).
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
  coop: {method: ecla, fusion: kf, ra_lim: 3.73, robot_area: 0.9136, best_only: true, opportunistic_fraction: 0.1}
  robots:
    - {x0: [1.5, 6.0, 0.0], goal: [10.5, 6.0], speed: 0.15, advanced: true}
    - {x0: [10.2, 5.0, 3.14159], goal: [1.8, 5.0], speed: 0.14}
    - {x0: [1.2, 4.0, 0.0], goal: [10.8, 4.0], speed: 0.16}
    - {x0: [9.9, 7.0, 3.14159], goal: [2.1, 7.0], speed: 0.13}
    - {x0: [1.65, 8.0, 0.0], goal: [10.35, 8.0], speed: 0.145}
variants:
  - {label: TCLA, set: [coop.method=tcla]}
  - {label: "ECLA 3.73", set: [coop.method=ecla, coop.ra_lim=3.73]}
  - {label: "ECLA 5.6", set: [coop.method=ecla, coop.ra_lim=5.6]}
  - {label: "ECLA 11.2", set: [coop.method=ecla, coop.ra_lim=11.2]}
  # beyond the thesis: TCLA with an iterated EKF update (5 relinearisations); same messages as TCLA.  It
  # shows how much of TCLA's NEES is linearisation (little, here) and how much is double counting
  - {label: TCLA-IEKF, set: [coop.method=tcla, coop.tcla_iterations=5]}
  # CI does not double-count, so a poor neighbour leaves R_A above the limit: a hold-off between the
  # exchanges a robot initiates keeps it from re-requesting at every round trip (beyond the thesis).
  # 2 s leaves ~3 tries in the ~7.5-s window of two robots crossing; measured (20 min, seed 1, f = 0): hold-off
  # 0 -> 1328 msgs, P_x 0.34; 2 s -> 708, 0.14, ratio 0.82; 5 s -> 692, 0.20, ratio 1.84 (R2 misses a
  # crossing late in the run); 10 s -> 332, 9.6 (robots miss whole crossings)
  - {label: "ECLA-CI 3.73", set: [coop.method=ecla, coop.fusion=ci, coop.ra_lim=3.73, coop.min_request_interval=2.0]}
  # beyond the thesis: the decentralized fusion of Luft et al. (IJRR 2018, estimation/fusion_luft.py, with the
  # third-party bound), through this diagram's network: 147-byte messages, each pair's factor handed over on
  # the pair's turn (estimation/luft_exchange.py).  The thesis rows above keep fusion kf / ci.
  - {label: TCLA-luft, set: [coop.method=tcla, coop.fusion=luft]}
  - {label: "ECLA-luft 3.73", set: [coop.method=ecla, coop.fusion=luft, coop.ra_lim=3.73]}
sweep:
  param: coop.ra_lim
  values: [3.73, 5.6, 11.2]
  seeds: 1
