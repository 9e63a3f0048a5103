# The drone starts behind the user: it must come round to the front, never
# approach from behind (paper §IV-B).
name: from-behind
description: >
  The user faces -x with the drone 2.5 m behind them (at +x). After the stretch
  the drone must pass around the user at a safe distance and arrive in front.
duration_s: 60
operator:
  start_s: 2.0
drone:
  position: [2.5, {range: [-0.3, 0.3]}, 0.0]
  yaw_deg: 180
human:
  height_m: {range: [1.55, 1.90]}
  arm_length_m: {range: [0.55, 0.75]}
  position: [0.0, 0.0]
  facing_deg: {range: [170, 190]}
  gesture: bent
  script:
    - {t: 8.0, action: stretch}
expect:
  landed: true
  max_landing_error_m: 0.05
  no_violations: true
  never_from_behind: true
  min_chest_distance_m: 0.45
  final_states: [landed_on_palm]
