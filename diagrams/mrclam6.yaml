# UTIAS MRCLAM data set 6 (5 iRobot Creates, 15 landmarks, ~890 s of common odometry and Vicon):
# dead reckoning, TCLA and ECLA replayed on the logged odometry and camera range/bearing.
#   evloc run diagrams/mrclam6.yaml --out out/mrclam6
#   evloc run diagrams/mrclam6.yaml --set data=DIR                        (another MRCLAM_DatasetN folder)
#   evloc run diagrams/mrclam6.yaml --set landmarks=true --set advanced=[]  (landmarks, no advanced robot)
#   evloc run diagrams/mrclam6.yaml --set duration=120                    (the first 120 s)
#   evloc run diagrams/mrclam6.yaml --set fusion=kf --set ra_lim=8        (the thesis's fusion)
#   evloc run diagrams/mrclam6.yaml --set message_budget_per_min=20      (ECLA: a group budget, sent per minute)
#   evloc run diagrams/mrclam6.yaml --set fusion=kf --set network.latency=0.1 --set network.loss=0.3 \
#       --set network.retries=2                                           (a lossy radio, with retries)
# Robot 1 is advanced (ground truth + noise at 1 Hz) and not evaluated; RMSE and NEES are over the others.
# fusion: luft (Luft et al., IJRR 2018, estimation/fusion_luft.py; in-process delivery) is the default;
# kf and ci are the thesis's relative updates (estimation/mrclam_replay.py), which also run over a
# network (network.latency > 0 or network.loss > 0: the Drake diagram of systems/mrclam_replay.py).
# ra_lim 0: R_A,lim from the priors, 9 pi sigma_rho^2 / A_R = 4.49 (sigma_rho 0.12 m, the Create's disc).
# fusion luft's odometry (estimation/luft_replay.py): the commanded speeds are scaled by the speed-scale
# error the advanced robot measures on its own global fixes (-4.4 % here; 0 without an advanced robot), and
# the speed noise carries a residual scale error of 4.5 % over 22 s (a_v = 0.259 instead of 0.15).
# landmarks: true (estimation/landmark_fusion.py): landmark range sd grows with range (0.12 m at 3 m, half
# of D_r = 6 m: 0.04 m per m, at least 0.03 m), bearing sd 0.02 rad, the surveyed positions' sd; a reading
# whose chi-square (single-observation noise) exceeds 13.8 (99.9 %) is refused and counted
# (refused.gated_landmark); the camera's shared error is inflated per robot, over all landmarks it sees.
kind: mrclam
title: "MRCLAM data set 6: dead reckoning, TCLA and ECLA"
reference: TCLA
data: ../shared/data/mrclam/MRCLAM_Dataset6
landmarks: false
advanced: [1]
fusion: luft
ra_lim: 0.0
duration: 0.0
seed: 0
network: {latency: 0.0, loss: 0.0, reply_timeout: 1.0, retries: 0}
variants:
  - {label: DR, set: [method=dr]}
  - {label: TCLA, set: [method=tcla]}
  - {label: ECLA, set: [method=ecla]}
