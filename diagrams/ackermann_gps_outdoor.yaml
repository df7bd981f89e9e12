# Thesis §10.1.3: the outdoor Ackermann robot; GPS through the IGEPv2 (USB link), event gate
# N_sat > N_sat,min = 6 and R_p scaled by N_sat. GPS outages and low N_sat give no correction.
# A GPS fix cannot shrink the 3-sigma ellipse to the robot's size, so R_A,lim is far above the indoor values.
title: "Ackermann NXT outdoors, GPS via IGEPv2, N_sat,min = 6 (thesis §10.1.3)"
reference: odometry
scenario:
  name: ackermann_gps
  duration: 1800.0
  seed: 3
  global_sensor: gps
  robot: {kind: ackermann}
  profile: thesis
  filter: {name: KF2e4m}
  trigger: {kind: ellipse, ra_lim: 400.0, n_sat_min: 6}   # R_A,lim not stated for this run (L14983); 400 = a 3-sigma ellipse of ~10 m^2, about twice what a GPS fix leaves
  link: {kind: usb}
  navigation: {path: rectangle, size: 8.0, speed: 0.14}
variants:
  - label: odometry
    set: [filter.name=ODOMETRY, trigger.kind=none]
  - label: KF2e4m GPS EBGC
    set: []
