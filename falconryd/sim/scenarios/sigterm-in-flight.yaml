# systemd stops the service mid-flight: SIGTERM means "land, then exit".
name: sigterm-in-flight
description: >
  The daemon receives SIGTERM at 10–12 s, during the approach. Expected: it lands
  the drone (in place, high-level land) within daemon.shutdown_timeout_s and
  exits 0; on restart it comes up disarmed.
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
  - {kind: sigterm, t: {range: [10.0, 12.0]}}
expect:
  lands_after_sigterm: true
  no_violations: true
  final_states: [landed, idle]
