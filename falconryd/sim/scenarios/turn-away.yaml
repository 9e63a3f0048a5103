# Issue 11: the user turns their back in the middle of the approach, then turns back.
name: turn-away
description: >
  User standing at the origin facing +x, the drone 2.5 m in front. The user stretches
  at 8 s; during the approach (inside r_v or just outside it) they turn their back to
  the drone, arm still out, hold for a few seconds, and turn back. The drone must not
  close in from behind the user: it goes round outside r_v or waits, and lands once
  the user faces it again.
duration_s: 60
operator:
  start_s: 2.0
drone:
  position: [{range: [2.2, 2.8]}, {range: [-0.4, 0.4]}, 0.0]
  yaw_deg: 180
human:
  height_m: {range: [1.55, 1.90]}
  arm_length_m: {range: [0.55, 0.75]}
  position: [0.0, 0.0]
  facing_deg: {range: [-15, 15]}
  gesture: bent
  script:
    - {t: 8.0, action: stretch}
    - {t: {range: [9.5, 11.0]}, action: turn, facing_deg: 180, rate_dps: {range: [90, 180]}}
    - {t: {range: [14.0, 15.0]}, action: turn, facing_deg: 0, rate_dps: {range: [90, 180]}}
mocap:
  noise_m: {range: [0.0003, 0.001]}
expect:
  never_from_behind: true
  stays_in_fence: true
  landed: true
  max_landing_error_m: 0.03
  no_violations: true
  min_chest_distance_m: 0.50
  final_states: [landed_on_palm]
