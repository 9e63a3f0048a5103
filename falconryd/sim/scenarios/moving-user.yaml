# The paper's §V-B "the user moving around": the drone follows the palm.
name: moving-user
description: >
  The user stretches at 8 s and walks while holding the arm out: a few steps to
  the left, turning, then back; the drone follows and lands once the user stops.
duration_s: 60
operator:
  start_s: 2.0
drone:
  position: [2.5, 0.0, 0.0]
  yaw_deg: 180
human:
  height_m: {range: [1.55, 1.90]}
  arm_length_m: {range: [0.55, 0.75]}
  position: [0.0, 0.0]
  facing_deg: 0
  gesture: bent
  script:
    - {t: 8.0, action: stretch}
    - {t: 11.0, action: walk, to: [0.3, 1.2], speed_mps: {range: [0.4, 0.8]}}
    - {t: 13.0, action: face_drone, rate_dps: 60}
    - {t: 18.0, action: walk, path: [[-0.4, 0.6], [-0.4, -0.2], [0.2, -0.6]],
       speed_mps: {range: [0.4, 1.0]}}
expect:
  stays_in_fence: true
  landed: true
  max_landing_error_m: 0.05
  no_violations: true
  final_states: [landed_on_palm]
