"""Readers for the real-autopilot packet captures in ``tests/data`` (pcap, Ethernet, gzipped).

The captures are copies of ``shared/captures`` (see its README: PX4 v1.15 and ArduCopter 4.7
SITLs flown by the bridge daemon), compressed with ``gzip -9 -n`` and otherwise unchanged, so a
fresh clone replays them.

Only the standard library: pcap records, IPv4, UDP payloads and TCP streams reassembled per
direction by sequence number (the captures are loopback, so there is no loss to repair, but
retransmitted segments are dropped by their sequence number).
"""

from __future__ import annotations

import gzip
import struct
from dataclasses import dataclass, field
from pathlib import Path

CAPTURES = Path(__file__).resolve().parent / "data"
PX4_PCAP = CAPTURES / "px4-offboard-flight.pcap.gz"
ARDUPILOT_PCAP = CAPTURES / "arducopter-guided-flight.pcap.gz"


@dataclass
class Packet:
    time: float
    proto: int
    src: tuple[str, int]
    dst: tuple[str, int]
    payload: bytes
    tcp_seq: int = 0
    tcp_flags: int = 0


def read_pcap(path: Path) -> list[Packet]:
    data = gzip.decompress(path.read_bytes()) if path.suffix == ".gz" else path.read_bytes()
    magic, _, _, _, _, _, linktype = struct.unpack("<IHHiIII", data[:24])
    if magic != 0xA1B2C3D4 or linktype != 1:
        raise ValueError(f"{path}: not a little-endian Ethernet pcap")
    out: list[Packet] = []
    i = 24
    while i + 16 <= len(data):
        sec, usec, caplen, _ = struct.unpack("<IIII", data[i : i + 16])
        pkt = data[i + 16 : i + 16 + caplen]
        i += 16 + caplen
        if struct.unpack(">H", pkt[12:14])[0] != 0x0800:
            continue
        ip = pkt[14:]
        ihl = (ip[0] & 15) * 4
        total = struct.unpack(">H", ip[2:4])[0]
        proto = ip[9]
        src_ip = ".".join(map(str, ip[12:16]))
        dst_ip = ".".join(map(str, ip[16:20]))
        l4 = ip[ihl:total]
        sport, dport = struct.unpack(">HH", l4[:4])
        t = sec + usec * 1e-6
        if proto == 17:
            out.append(Packet(t, proto, (src_ip, sport), (dst_ip, dport), bytes(l4[8:])))
        elif proto == 6:
            seq = struct.unpack(">I", l4[4:8])[0]
            off = (l4[12] >> 4) * 4
            out.append(
                Packet(t, proto, (src_ip, sport), (dst_ip, dport), bytes(l4[off:]), seq, l4[13])
            )
    return out


@dataclass
class TcpStream:
    """One direction of one TCP connection: its bytes and when each segment arrived."""

    src: tuple[str, int]
    dst: tuple[str, int]
    segments: list[tuple[float, bytes]] = field(default_factory=list)
    fin_time: float | None = None

    @property
    def data(self) -> bytes:
        return b"".join(s for _, s in self.segments)


def tcp_streams(packets: list[Packet]) -> list[TcpStream]:
    """Every direction of every TCP connection, bytes in order, retransmissions dropped."""
    streams: dict[tuple, TcpStream] = {}
    next_seq: dict[tuple, int] = {}
    for p in packets:
        if p.proto != 6:
            continue
        key = (p.src, p.dst)
        st = streams.setdefault(key, TcpStream(p.src, p.dst))
        if p.tcp_flags & 0x02:  # SYN
            next_seq[key] = (p.tcp_seq + 1) & 0xFFFFFFFF
            continue
        if p.payload:
            expected = next_seq.get(key, p.tcp_seq)
            if p.tcp_seq == expected:
                st.segments.append((p.time, p.payload))
                next_seq[key] = (p.tcp_seq + len(p.payload)) & 0xFFFFFFFF
        if p.tcp_flags & 0x01 and st.fin_time is None:  # FIN
            st.fin_time = p.time
    return list(streams.values())
