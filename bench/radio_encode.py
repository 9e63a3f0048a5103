"""Cost of encoding and sending one setpoint and one pose, per radio backend (µs per call).

    python3 bench/radio_encode.py [--n 20000]

Each backend's sans-IO protocol object encodes; "send" adds one
`socket.sendto` of the result on a real UDP socket to 127.0.0.1 (what the
backend's transport does per datagram). Reported per row: the best and the
median batch (of 15) in µs per call; the best is the figure to compare (the
median shows what other processes on the machine cost). Add a backend by
adding a function to BENCHES that returns {name: (best µs, median µs)}.
"""

from __future__ import annotations

import argparse
import contextlib
import socket
import time
from collections.abc import Callable

import numpy as np

from falconryd.geometry import quat_from_yaw
from falconryd.setpoint import Setpoint, SetpointKind

RUNS = 15


def per_call_us(fn: Callable[[int], object], n: int) -> tuple[float, float]:
    """(best, median) over RUNS batches of n // RUNS calls of the mean µs per call of fn(k);
    k keeps counting across batches (it is the protocol's clock: it must not go backwards).
    The best batch is the cost without interference from other processes on the machine."""
    batch = max(1, n // RUNS)
    runs = []
    for r in range(RUNS):
        t0 = time.perf_counter()
        for k in range(r * batch, (r + 1) * batch):
            fn(k)
        runs.append((time.perf_counter() - t0) / batch * 1e6)
    return float(min(runs)), float(np.median(runs))


def udp_pair() -> tuple[socket.socket, socket.socket]:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 16)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.connect(rx.getsockname())
    tx.setblocking(False)
    return tx, rx


def _send_all(tx: socket.socket, datagrams: list[bytes]) -> None:
    for d in datagrams:
        # Receive buffer full: the kernel drops it; the cost was paid all the same.
        with contextlib.suppress(BlockingIOError):
            tx.send(d)


def bench_mavlink(n: int) -> dict[str, tuple[float, float]]:
    """MavlinkProtocol: SET_POSITION_TARGET_LOCAL_NED and ODOMETRY / VISION_POSITION_ESTIMATE."""
    from falconryd.radio.mavlink_protocol import MavlinkProtocol

    sp = Setpoint(
        SetpointKind.POSITION,
        position=np.array([0.5, 0.2, 1.1]),
        velocity=np.array([0.1, 0.0, 0.0]),
        yaw_rad=0.3,
    )
    p, q = np.array([0.5, 0.2, 1.1]), quat_from_yaw(0.3)
    out: dict[str, tuple[float, float]] = {}
    tx, rx = udp_pair()
    try:
        for signed in (False, True):
            tag = " signed" if signed else ""
            key = bytes(range(32)) if signed else None
            proto = MavlinkProtocol(signing_key=key)
            proto.mode = "OFFBOARD"  # steady state: no mode request mixed into the stream
            out[f"mavlink setpoint encode{tag}"] = per_call_us(
                lambda k, proto=proto: proto.setpoint(sp, k * 1e-3), n
            )
            out[f"mavlink setpoint encode+send{tag}"] = per_call_us(
                lambda k, proto=proto: _send_all(tx, proto.setpoint(sp, k * 1e-3)), n
            )
            for message in ("odometry", "vision_position_estimate"):
                # pose_rate_hz=100 and 20 ms steps: every call encodes (no decimation skips).
                proto = MavlinkProtocol(pose_message=message, pose_rate_hz=100.0, signing_key=key)
                out[f"mavlink pose {message} encode{tag}"] = per_call_us(
                    lambda k, proto=proto: proto.pose(p, q, k * 0.02, k * 0.02), n
                )
            proto = MavlinkProtocol(pose_rate_hz=100.0, signing_key=key)
            out[f"mavlink pose odometry encode+send{tag}"] = per_call_us(
                lambda k, proto=proto: _send_all(tx, proto.pose(p, q, k * 0.02, k * 0.02)), n
            )
    finally:
        tx.close()
        rx.close()
    return out


def bench_crtp(n: int) -> dict[str, tuple[float, float]]:
    """CrtpProtocol: generic-commander setpoints and extpose; "cflib send" is the backend's
    real path: a cflib CRTPPacket handed to cflib's own UdpDriver.send_packet."""
    from cflib.crtp.crtpstack import CRTPPacket
    from cflib.crtp.udpdriver import UdpDriver

    from falconryd.radio.crtp import CrtpProtocol

    pos = Setpoint(SetpointKind.POSITION, position=np.array([0.5, 0.2, 1.1]), yaw_rad=0.3)
    vel = Setpoint(SetpointKind.VELOCITY, velocity=np.array([0.2, 0.0, 0.1]), yaw_rad=0.3)
    p, q = np.array([0.5, 0.2, 1.1]), quat_from_yaw(0.3)
    out: dict[str, tuple[float, float]] = {}
    tx, rx = udp_pair()
    driver = UdpDriver()
    driver.socket = tx  # what connect() would set; no receive thread needed to send

    def cflib_send(datagrams: list[bytes]) -> None:
        for d in datagrams:
            with contextlib.suppress(BlockingIOError):
                driver.send_packet(CRTPPacket(d[0], d[1:]))

    try:
        proto = CrtpProtocol(pose_rate_hz=100.0)
        proto.pose(p, q, 0.0, 0.0)  # a yaw estimate for the velocity yaw hold
        out["crtp setpoint position encode"] = per_call_us(lambda k: proto.setpoint(pos, k), n)
        out["crtp setpoint velocity encode"] = per_call_us(lambda k: proto.setpoint(vel, k), n)
        out["crtp setpoint position encode+send"] = per_call_us(
            lambda k: _send_all(tx, proto.setpoint(pos, k)), n
        )
        out["crtp setpoint position encode+cflib send"] = per_call_us(
            lambda k: cflib_send(proto.setpoint(pos, k)), n
        )
        # 20 ms steps at pose_rate_hz=100: every call encodes (no decimation skips).
        out["crtp pose extpose encode"] = per_call_us(
            lambda k: proto.pose(p, q, k * 0.02, k * 0.02 + 1.0), n
        )
        proto = CrtpProtocol(pose_rate_hz=100.0)
        out["crtp pose extpose encode+cflib send"] = per_call_us(
            lambda k: cflib_send(proto.pose(p, q, k * 0.02, k * 0.02)), n
        )
    finally:
        driver.socket = None
        tx.close()
        rx.close()
    return out


BENCHES: list[Callable[[int], dict[str, tuple[float, float]]]] = [bench_mavlink, bench_crtp]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="calls per measurement")
    args = ap.parse_args()
    print(f"{'':52s} {'best µs':>8} {'median µs':>10}")
    for bench in BENCHES:
        for name, (best, med) in bench(args.n).items():
            print(f"{name:52s} {best:8.2f} {med:10.2f}")


if __name__ == "__main__":
    main()
