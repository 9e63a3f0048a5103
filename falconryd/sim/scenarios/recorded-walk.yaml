# A real person's walk: the chest path replayed from the authors' recording
# 2025-02-28-15-28-16 (chest device carried over ~4 m), the arm scripted.
name: recorded-walk
description: >
  The chest follows the recorded walk (from 53 s of the recording, shifted to
  start at the origin) while the user holds the arm out from 8 s on; the drone
  follows the palm and lands when the user has stopped.
duration_s: 60
operator:
  start_s: 2.0
drone:
  position: [2.5, 0.0, 0.0]
  yaw_deg: 180
human:
  height_m: 1.70
  arm_length_m: 0.65
  position: [0.0, 0.0]
  facing_deg: 0
  gesture: bent
  replay: {flight: 2025-02-28-15-28-16, body: chest, from_s: 45.0, origin: [0.0, 1.9]}
  script:
    - {t: 8.0, action: stretch}
expect:
  no_violations: true
  final_states: [landed_on_palm, hover, approach, stay]
