# The palm held right at the gesture threshold d_th = 0.30 m, with a strong
# tremor: the gesture must not chatter between STAY and APPROACH.
name: threshold-chatter
description: >
  At 8 s the user holds the palm at d = 0.30 m (the threshold) with a 6 mm
  tremor for 10 s, then stretches at 18 s.
duration_s: 50
operator:
  start_s: 2.0
drone:
  position: [2.5, 0.0, 0.0]
  yaw_deg: 180
human:
  height_m: 1.70
  arm_length_m: {range: [0.55, 0.75]}
  position: [0.0, 0.0]
  facing_deg: 0
  gesture: bent
  tremor_m: 0.006
  script:
    - {t: 8.0, action: reach, d_m: {range: [0.29, 0.31]}}
    - {t: 18.0, action: stretch}
expect:
  max_gesture_changes: 3
  no_violations: true
  landed: true
  final_states: [landed_on_palm]
