# Thesis Table 10.3: the Ackermann NXT follows a double square for 30 min with KF2e4m EBGC
# (Alg. 12, no-slip model (3.52), pose model (3.11)), R_A,lim = 1.2, Kalman global correction with (8.1).
title: "Ackermann NXT, double square, 30 min, KF2e4m EBGC (thesis Table 10.3)"
reference: odometry
scenario:
  name: ackermann_double_square
  duration: 1800.0
  seed: 2
  global_sensor: camera
  robot: {kind: ackermann}
  profile: thesis                 # (8.1) + Kalman correction, Table 8.2 noise
  filter: {name: KF2e4m}
  trigger: {kind: ellipse, ra_lim: 1.2}
  navigation: {path: double_square, size: 1.2, speed: 0.14}
variants:
  - label: odometry
    set: [filter.name=ODOMETRY, trigger.kind=none]
  - label: KF2e4m (local)
    set: [trigger.kind=none]
  - label: KF2e4m EBGC
    set: []
