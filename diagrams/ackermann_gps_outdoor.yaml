# Thesis §10.1.3: the outdoor Ackermann robot; GPS through the IGEPv2 (USB link), event gate
# N_sat > N_sat,min = 6 and R_p scaled by N_sat. GPS outages and low N_sat give no correction.
title: "Ackermann NXT outdoors, GPS via IGEPv2, N_sat,min = 6 (thesis §10.1.3)"
reference: odometry
scenario:
  name: ackermann_gps
  duration: 1800.0
  seed: 3
  global_sensor: gps
  robot: {kind: ackermann}
  filter: {name: KF2e4m, correction: kalman}
  trigger: {kind: ellipse, ra_lim: 1.2, n_sat_min: 6}
  link: {kind: usb}
  navigation: {path: rectangle, size: 8.0, speed: 0.14}
variants:
  - label: odometry
    set: [filter.name=ODOMETRY, trigger.kind=none]
  - label: KF2e4m GPS EBGC
    set: []
