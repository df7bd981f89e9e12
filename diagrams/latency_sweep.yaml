# Issue #9: one-way link latency against the delay handling, 10-min square, differential robot.
#   evloc sweep diagrams/latency_sweep.yaml                 (latency 0 ... 0.5 s x 5 seeds, every variant)
# Variants: no compensation, (8.1) with a Kalman correction, (8.2) with the simplified correction (the
# thesis's Table 9.3 choice), and the out-of-sequence update at the capture instant (history, the
# default profile). The first three keep the thesis's noise model and guard (profile: thesis).
title: "Link latency vs delay handling, 10-min square (issue #9)"
scenario:
  name: latency_sweep
  duration: 600.0
  seed: 1
  global_sensor: camera
  profile: thesis
  robot: {kind: differential}
  filter: {name: KF2s4m}
  trigger: {kind: ellipse, ra_lim: 0.5}
  link: {kind: bluetooth}
  navigation: {path: square, size: 2.0, speed: 0.14}
variants:
  - label: none
    set: [filter.correction=kalman, filter.delay_compensation=none]
  - label: (8.1)
    set: [filter.correction=kalman, filter.delay_compensation=thesis]
  - label: (8.2)
    set: [filter.correction=simplified, filter.delay_compensation=thesis]
  - label: history
    set: [profile=default]
sweep:
  param: link.latency
  values: [0.0, 0.05, 0.1, 0.2, 0.3, 0.5]
  seeds: 5
