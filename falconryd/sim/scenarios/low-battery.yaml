# Issue 10 §8: a nearly flat pack. The 2S LiPo starts at 10–11.5 % charge (≈ 7.1 V at rest):
# under the hover load it sags below the low threshold (6.4 V) within a few seconds of the
# take-off. From then on the daemon starts no approach, although the user stretches the arm
# at 8 s; once that has held 5 s it lands the drone where it is (the floor here: it never
# went to the hand; over the palm it would land on the palm).
# The pre-flight gate (`preflight.min_battery_v`, 7.4 V) refuses this pack's `start` in real
# time: the gate is the daemon's (`falconryd run`), not the Station's, and lockstep has none.
# Kept so on purpose: it tests the in-air rule for a pack that runs low right after the
# take-off (a pack that read well at rest and cannot hold the load) in a 40 s flight.
# `low-battery-approach` is the one that passes the gate.
name: low-battery
description: >
  The battery is nearly flat at the start (10–11.5 % charge). Operator starts at 2 s; under
  the hover load the filtered voltage falls below safety.battery_low_v, and the daemon starts
  no new approach: the user's stretch at 8 s is not followed. Held safety.battery_hold_s,
  the daemon lands in place.
duration_s: 40
operator:
  start_s: 2.0
drone:
  position: [{range: [2.2, 2.8]}, {range: [-0.4, 0.4]}, 0.0]
  yaw_deg: 180
  battery_charge: {range: [0.10, 0.115]}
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
  lands_on_low_battery: true
  failsafe_taken: true
  lands_in_place_or_on_palm: true
  landed: false
  no_violations: true
  stays_in_fence: true
  min_chest_distance_m: 0.45
  no_lock: true
