"""The simulated drone's radio endpoints, both driving the same `Flapper`.

- `CrtpVehicle` / `serve_crtp`: a Crazyflie speaking CRTP over UDP (cflib's `udp://` driver).
- `MavlinkVehicle` / `serve_mavlink`: a PX4-style MAVLink 2 vehicle over UDP.

Each endpoint is sans-IO (`receive(datagram, now)`, `poll(now)` → datagrams),
with an asyncio UDP server around it.
"""

from falconryd.sim.crtp_vehicle import CrtpServer, CrtpVehicle, serve_crtp
from falconryd.sim.mavlink_vehicle import MavlinkServer, MavlinkVehicle, serve_mavlink

__all__ = [
    "CrtpServer",
    "CrtpVehicle",
    "MavlinkServer",
    "MavlinkVehicle",
    "serve_crtp",
    "serve_mavlink",
]
