# The drone's rigid body disappears from the mocap stream mid-approach: the
# firmware has no timeout on external pose, so the PC must react.
name: drone-mocap-dropout
description: >
  During the approach (10–11.5 s) the drone body is missing from every frame for
  1.5 s. Expected: brake within drone_stale_brake_s, then land in place (slow
  descent) once the pose is older than drone_stale_land_s; no resumption.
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
  - {kind: mocap_dropout, body: drone, t: {range: [10.0, 11.5]}, duration_s: 1.5}
expect:
  failsafe_taken: true
  landed: false
  lands_in_place: true
  no_violations: true
  final_states: [landed, idle]
