# The paper's experiment (§V-A): the user stands, stretches the arm, the drone
# comes from ~2.5 m in front and lands on the palm.
name: palm-landing
description: >
  User standing at the origin facing +x, arm bent; the drone on the floor 2.5 m
  in front. Operator starts at 2 s (takeoff to 1.0 m in 3 s); the user stretches
  the arm at 8 s and holds it out until the drone has landed.
duration_s: 45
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
mocap:
  noise_m: {range: [0.0003, 0.001]}
expect:
  never_from_behind: true
  stays_in_fence: true
  landed: true
  max_landing_error_m: 0.05
  no_violations: true
  min_chest_distance_m: 0.45
  max_time_to_land_s: 35
  final_states: [landed_on_palm]
