# Issue 10 §8, through the pre-flight gate: a pack that passes `preflight.min_battery_v`
# (7.4 V at rest) and runs low during an approach. In the 2S model (sim/lipo.py) the gate's
# 7.4 V is 27.5 % charge at rest; this pack has 29 % (7.42 V). A pack the gate accepts
# holds a hover for a minute before it is low, so the flight is long: under the hover load
# the filtered voltage falls below the low threshold (6.4 V) at ≈ 62.3 s and counts as low
# 5 s later, ≈ 67.4 s (CRTP; MAVLink ≈ 1 s later). The user stretches at 56 s — before
# "below low", which starts no new approach, so the approach begins — and from 58 s walks
# sideways with the arm out, back and forth (6.0 m at 0.45–0.6 m/s: stops between ≈ 68.0
# and 71.3 s); the drone follows the palm. The walk outlasts the low on both backends, so
# the low comes while the drone still follows (it lands in place: on the floor, or on the
# palm if it is over it), or — for the fastest walkers — during the last approach or the
# final descent (the descent onto the palm finishes): the rule of docs/interaction.md in
# each case (`lands_by_the_battery_rule`). A shorter walk (4.4 m at 0.5–0.7 m/s, before
# issue 10's sixth session) let some MAVLink seeds land on the palm before the low, and the
# scenario then tested nothing. tests/test_lipo.py covers the final-descent branch sans-IO.
name: low-battery-approach
description: >
  A pack just above the pre-flight threshold (29 % charge, 7.42 V at rest). The user
  stretches at 56 s and walks sideways with the arm out; the battery counts as low
  (safety.battery_low_v held safety.battery_hold_s) during the approach or the final
  descent, and the drone comes down by the battery rule: the final descent finishes on
  the palm, anywhere else it lands in place.
duration_s: 85
operator:
  start_s: 2.0
drone:
  position: [{range: [2.2, 2.8]}, {range: [-0.4, 0.4]}, 0.0]
  yaw_deg: 180
  battery_charge: 0.29
human:
  height_m: {range: [1.55, 1.90]}
  arm_length_m: {range: [0.55, 0.75]}
  position: [0.0, 0.0]
  facing_deg: {range: [-15, 15]}
  gesture: bent
  script:
    - {t: 56.0, action: stretch}
    - {t: 58.0, action: walk, path: [[0.0, 1.2], [0.0, -0.8], [0.0, 1.0], [0.0, 0.0]],
       speed_mps: {range: [0.45, 0.6]}}
mocap:
  noise_m: {range: [0.0003, 0.001]}
expect:
  lands_on_low_battery: true
  lands_by_the_battery_rule: true
  no_violations: true
  stays_in_fence: true
  min_chest_distance_m: 0.45
  no_lock: true
