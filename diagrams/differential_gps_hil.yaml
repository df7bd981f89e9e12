# The HIL demo (`evloc hil demo`): the differential NXT on the 2 m square, KF EBGC (Alg. 12 with the
# event-based global correction, R_A,lim = 0.5) corrected by a GPS fix with heading instead of the
# overhead camera. It is the scenario of tests/test_hil_e2e.py's 60-s square test, with the default profile
# (the test runs it with profile thesis and the Kalman correction, with which its limits were measured);
# over the bridge the robot is the NXT emulator and the fixes come from the GPS emulator over MAVLink.
title: "Differential NXT, square path, GPS EBGC over the HIL bridge"
reference: odometry
scenario:
  name: hil_square
  duration: 60.0
  Ts: 0.05
  seed: 1
  global_sensor: gps
  profile: default                # motion process noise, history delay handling, Kalman correction, chi-square gate
  robot: {kind: differential}
  filter: {name: KF2s4m, correction: kalman}
  trigger: {kind: ellipse, ra_lim: 0.5, abrupt_motion: true}
  link: {kind: bluetooth}
  navigation: {path: square, size: 2.0, speed: 0.14}
variants:
  - label: odometry
    set: [filter.name=ODOMETRY, trigger.kind=none]
  - label: KF EBGC (GPS)
    set: []
