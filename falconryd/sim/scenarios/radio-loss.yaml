# The radio goes silent mid-approach: nothing passes either way.
name: radio-loss
description: >
  At 10.5 s the radio link is silent for 0.8 s: the firmware levels out after
  500 ms of no setpoints (holding its height); the PC must see the link as lost
  (radio.link_timeout_s, 0.5 s) and hold (FAILSAFE). A flight that lost its link
  never resumes by itself: once the link is back the drone lands in place and the
  daemon waits in `halted` for the operator's `reset`. A silence over 2 s would
  stop the motors: the firmware's setpoint watchdog, the drone's dead-man.
duration_s: 40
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
  script:
    - {t: 8.0, action: stretch}
faults:
  - {kind: radio_silence, t: 10.5, duration_s: 0.8}
expect:
  failsafe_taken: true
  no_violations: true
  no_lock: true
  final_states: [halted]
