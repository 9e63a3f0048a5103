# The paper's §V-B: switching between STAY (arm bent) and APPROACH (stretched).
name: stay-approach
description: >
  The user stretches at 8 s, bends at 12 s (the drone must stop: STAY), stretches
  again at 15 s, bends at 18.5 s, and stretches for good at 21 s.
duration_s: 50
operator:
  start_s: 2.0
drone:
  position: [{range: [2.3, 2.8]}, {range: [-0.3, 0.3]}, 0.0]
  yaw_deg: 180
human:
  height_m: {range: [1.55, 1.90]}
  arm_length_m: {range: [0.55, 0.75]}
  position: [0.0, 0.0]
  facing_deg: 0
  gesture: bent
  script:
    - {t: 8.0, action: stretch}
    - {t: 12.0, action: bend, duration_s: {range: [0.3, 0.5]}}
    - {t: 15.0, action: stretch}
    - {t: 18.5, action: bend, duration_s: {range: [0.3, 0.5]}}
    - {t: 21.0, action: stretch}
expect:
  landed: true
  max_landing_error_m: 0.05
  no_violations: true
  no_approach_while_bent: true
  final_states: [landed_on_palm]
