"""Minimal pcap / pcapng reader: the UDP datagrams of a capture, for `falconryd mocap decode`.

Reads classic pcap (µs and ns, either byte order) and pcapng (section,
interface, enhanced and simple packet blocks, either byte order); link types
Ethernet (with VLAN tags), raw IPv4, BSD loopback and Linux cooked (SLL,
SLL2). IPv4 fragments are reassembled. Anything malformed raises
`PcapError` naming the block and offset.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from falconryd.errors import FalconrydError


class PcapError(FalconrydError):
    """A capture file cannot be read."""


@dataclass(frozen=True, slots=True)
class UdpDatagram:
    time_s: float
    src: str
    sport: int
    dst: str
    dport: int
    payload: bytes


LINK_NULL, LINK_ETHERNET, LINK_RAW, LINK_RAW_IPV4, LINK_SLL, LINK_SLL2 = 0, 1, 101, 228, 113, 276


# An IPv4 datagram's fragments: (source, destination, identification).
_FragKey = tuple[bytes, bytes, int]


def read_udp(path: str | Path) -> Iterator[UdpDatagram]:
    """Every IPv4/UDP datagram of a pcap or pcapng file, in file order."""
    data = Path(path).read_bytes()
    frags: dict[_FragKey, dict[int, bytes]] = {}
    for t, link, frame in _frames(data, str(path)):
        ip = _ip_packet(link, frame)
        if ip is None:
            continue
        dgram = _udp(ip, t, frags)
        if dgram is not None:
            yield dgram


def _frames(data: bytes, name: str) -> Iterator[tuple[float, int, bytes]]:
    if len(data) < 4:
        raise PcapError(f"{name}: too short to be a capture ({len(data)} bytes)")
    magic = data[:4]
    if magic == b"\x0a\x0d\x0d\x0a":
        yield from _pcapng(data, name)
        return
    for endian, scale in (("<", 1e-6), (">", 1e-6)):
        m = struct.unpack(endian + "I", magic)[0]
        if m in (0xA1B2C3D4, 0xA1B23C4D):
            yield from _pcap(data, name, endian, 1e-9 if m == 0xA1B23C4D else scale)
            return
    raise PcapError(f"{name}: not a pcap or pcapng file (magic {magic.hex()})")


def _pcap(data: bytes, name: str, e: str, scale: float) -> Iterator[tuple[float, int, bytes]]:
    if len(data) < 24:
        raise PcapError(f"{name}: truncated pcap header")
    link = struct.unpack_from(e + "I", data, 20)[0] & 0xFFFF
    pos = 24
    while pos + 16 <= len(data):
        sec, frac, incl, _orig = struct.unpack_from(e + "IIII", data, pos)
        pos += 16
        if pos + incl > len(data):
            raise PcapError(f"{name}: packet record at byte {pos - 16} runs past the end")
        yield sec + frac * scale, link, data[pos : pos + incl]
        pos += incl


def _pcapng(data: bytes, name: str) -> Iterator[tuple[float, int, bytes]]:
    pos = 0
    e = "<"
    links: list[tuple[int, float]] = []
    while pos + 12 <= len(data):
        btype = struct.unpack_from(e + "I", data, pos)[0]
        if btype == 0x0A0D0D0A:
            bom = data[pos + 8 : pos + 12]
            e = "<" if bom == b"\x4d\x3c\x2b\x1a" else ">"
            if bom not in (b"\x4d\x3c\x2b\x1a", b"\x1a\x2b\x3c\x4d"):
                raise PcapError(f"{name}: bad pcapng byte-order magic at byte {pos + 8}")
            links = []
        blen = struct.unpack_from(e + "I", data, pos + 4)[0]
        if blen < 12 or blen % 4 or pos + blen > len(data):
            raise PcapError(f"{name}: pcapng block at byte {pos} has bad length {blen}")
        body = data[pos + 8 : pos + blen - 4]
        if btype == 1 and len(body) >= 8:  # interface description
            link = struct.unpack_from(e + "H", body, 0)[0]
            links.append((link, _tsresol(body[8:], e)))
        elif btype == 6 and len(body) >= 20:  # enhanced packet
            iface, hi, lo, cap, _orig = struct.unpack_from(e + "IIIII", body, 0)
            if iface >= len(links) or 20 + cap > len(body):
                raise PcapError(f"{name}: enhanced packet block at byte {pos} is inconsistent")
            link, res = links[iface]
            yield ((hi << 32) | lo) * res, link, body[20 : 20 + cap]
        elif btype == 3 and len(body) >= 4 and links:  # simple packet
            orig = struct.unpack_from(e + "I", body, 0)[0]
            yield 0.0, links[0][0], body[4 : 4 + orig]
        pos += blen


def _tsresol(options: bytes, e: str) -> float:
    pos = 0
    while pos + 4 <= len(options):
        code, length = struct.unpack_from(e + "HH", options, pos)
        if code == 0:
            break
        if code == 9 and length >= 1:
            v = options[pos + 4]
            return 2.0 ** -(v & 0x7F) if v & 0x80 else 10.0**-v
        pos += 4 + (length + 3) // 4 * 4
    return 1e-6


def _ip_packet(link: int, frame: bytes) -> bytes | None:
    if link == LINK_ETHERNET:
        if len(frame) < 14:
            return None
        etype, pos = struct.unpack_from(">H", frame, 12)[0], 14
        while etype in (0x8100, 0x88A8) and len(frame) >= pos + 4:
            etype, pos = struct.unpack_from(">H", frame, pos + 2)[0], pos + 4
        return frame[pos:] if etype == 0x0800 else None
    if link in (LINK_RAW, LINK_RAW_IPV4):
        return frame if frame[:1] and frame[0] >> 4 == 4 else None
    if link == LINK_NULL:
        return frame[4:] if len(frame) > 4 and frame[4] >> 4 == 4 else None
    if link == LINK_SLL:
        return frame[16:] if len(frame) > 16 and frame[14:16] == b"\x08\x00" else None
    if link == LINK_SLL2:
        return frame[20:] if len(frame) > 20 and frame[0:2] == b"\x08\x00" else None
    return None


def _udp(ip: bytes, t: float, frags: dict[_FragKey, dict[int, bytes]]) -> UdpDatagram | None:
    if len(ip) < 20 or ip[0] >> 4 != 4:
        return None
    ihl = (ip[0] & 0x0F) * 4
    total = struct.unpack_from(">H", ip, 2)[0]
    ident, flags_frag = struct.unpack_from(">HH", ip, 4)
    if ip[9] != 17 or ihl < 20 or total < ihl or total > len(ip):
        return None
    src, dst = ip[12:16], ip[16:20]
    body = ip[ihl:total]
    more, offset = flags_frag & 0x2000, (flags_frag & 0x1FFF) * 8
    if more or offset:
        key = (src, dst, ident)
        parts = frags.setdefault(key, {})
        parts[offset] = body
        if more:
            return None
        # last fragment: reassemble if contiguous
        out, pos = bytearray(), 0
        for off in sorted(parts):
            if off != pos:
                return None
            out += parts[off]
            pos += len(parts[off])
        del frags[key]
        body = bytes(out)
    if len(body) < 8:
        return None
    sport, dport, ulen = struct.unpack_from(">HHH", body, 0)
    payload = body[8:ulen] if 8 <= ulen <= len(body) else body[8:]
    return UdpDatagram(t, _ip4(src), sport, _ip4(dst), dport, payload)


def _ip4(b: bytes) -> str:
    return ".".join(str(x) for x in b)
