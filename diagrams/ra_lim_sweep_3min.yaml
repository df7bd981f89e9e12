# Thesis Fig. 9.11: 3-min square runs of KF EBGC (Alg. 12) at different R_A,lim.
# evloc sweep diagrams/ra_lim_sweep_3min.yaml   (values and seeds below; override with --values/--seeds)
title: "KF EBGC, 3-min square, R_A,lim sweep (thesis Fig. 9.11)"
scenario:
  name: ra_lim_sweep
  duration: 180.0
  seed: 1
  global_sensor: camera
  robot: {kind: differential}
  profile: thesis
  filter: {name: KF2s4m}
  trigger: {kind: ellipse, ra_lim: 0.5}
  navigation: {path: square, size: 2.0, speed: 0.14}
sweep:
  param: trigger.ra_lim
  values: [0.0625, 0.125, 0.25, 0.5, 1.0, 2.0, 4.0]
  seeds: 5
