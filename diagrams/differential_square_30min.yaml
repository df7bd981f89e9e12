# Thesis Table 9.3: the differential NXT follows a square for 30 min (about 30 laps).
# Odometry (3.13)+(3.12), the local cascade KF (Alg. 12 without L_GM) and KF EBGC (Alg. 12 with the
# simplified correction (8.2) and P reset, R_A,lim = 0.5). Each robot navigates on its own estimate.
title: "Differential NXT, square path, 30 min (thesis Table 9.3)"
reference: odometry
scenario:
  name: differential_square
  duration: 1800.0
  Ts: 0.05
  seed: 1
  global_sensor: camera
  robot: {kind: differential}
  profile: thesis                 # (8.2) simplified correction, Table 8.1 noise, abrupt-motion guard
  filter: {name: KF2s4m}
  trigger: {kind: ellipse, ra_lim: 0.5}
  link: {kind: bluetooth}
  navigation: {path: square, size: 2.0, speed: 0.14}
variants:
  - label: odometry
    set: [filter.name=ODOMETRY, trigger.kind=none]
  - label: KF (local)
    set: [trigger.kind=none]
  - label: KF EBGC
    set: []
