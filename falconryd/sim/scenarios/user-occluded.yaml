# The palm is occluded (tracking-valid off) for a second mid-approach.
name: user-occluded
description: >
  At 10.5 s the hand body is streamed with tracking-valid off for 1 s: the
  drone must STAY (user data stale), then continue and land.
duration_s: 45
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
  script:
    - {t: 8.0, action: stretch}
faults:
  - {kind: occlusion, body: palm, t: 10.5, duration_s: 1.0}
expect:
  landed: true
  no_violations: true
  final_states: [landed_on_palm]
