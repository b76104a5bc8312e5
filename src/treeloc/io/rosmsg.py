"""Fast decoders of the few fixed-layout ROS messages a survey is made of.

``rosbags``' general deserialiser builds nested message objects (about 0.1 ms for an Odometry
message); a survey has one pose per 10-20 ms and one scan per 13-100 ms, so decoding would
cost more than reading the points of a LAZ file. The layouts of ``std_msgs/Header``,
``nav_msgs/Odometry``, ``tf2_msgs/TFMessage`` and ``sensor_msgs/LaserScan`` are fixed by their
definitions, so the fields needed are read straight from the serialised bytes:

* ROS 2 (CDR, XCDR1): a 4-byte encapsulation header (``00 01``: little-endian, ``00 00``:
  big-endian), then fields aligned to their size relative to the end of that header; strings
  are a ``uint32`` length that counts a terminating NUL.
* ROS 1: little-endian, packed (no alignment); strings are a ``uint32`` length, no NUL;
  ``Header`` starts with a ``uint32 seq``.

Every decoder is checked against ``rosbags``' deserialiser in the tests.
"""

from __future__ import annotations

import struct

import numpy as np
from numpy.typing import NDArray

_U32 = {"<": struct.Struct("<I"), ">": struct.Struct(">I")}
_STAMP = {"<": struct.Struct("<iI"), ">": struct.Struct(">iI")}
_SEVEN_F64 = {"<": struct.Struct("<7d"), ">": struct.Struct(">7d")}
_SEVEN_F32 = {"<": struct.Struct("<7f"), ">": struct.Struct(">7f")}


class Decoder:
    """A cursor over one serialised message (ROS 1 or CDR)."""

    __slots__ = ("buf", "pos", "cdr", "order")

    def __init__(self, raw: bytes | memoryview, ros1: bool) -> None:
        self.buf = raw
        self.cdr = not ros1
        if self.cdr:
            self.order = "<" if raw[1] == 1 else ">"
            self.pos = 4
        else:
            self.order = "<"
            self.pos = 0

    def align(self, n: int) -> None:
        if self.cdr:
            off = (self.pos - 4) % n
            if off:
                self.pos += n - off

    def u32(self) -> int:
        self.align(4)
        v = _U32[self.order].unpack_from(self.buf, self.pos)[0]
        self.pos += 4
        return int(v)

    def string(self) -> str:
        n = self.u32()
        s = bytes(self.buf[self.pos : self.pos + n])
        self.pos += n
        if self.cdr and s.endswith(b"\x00"):
            s = s[:-1]
        return s.decode("utf-8", errors="replace")

    def header(self) -> tuple[int, int, str]:
        """(sec, nanosec, frame_id) of a ``std_msgs/Header``."""
        if not self.cdr:
            self.pos += 4  # seq
        self.align(4)
        sec, nsec = _STAMP[self.order].unpack_from(self.buf, self.pos)
        self.pos += 8
        return int(sec), int(nsec), self.string()

    def pose7(self) -> tuple[float, ...]:
        """Seven float64: a position/translation and a quaternion ``x, y, z, w``."""
        self.align(8)
        v = _SEVEN_F64[self.order].unpack_from(self.buf, self.pos)
        self.pos += 56
        return v  # type: ignore[no-any-return]


_ROS1_HEAD = struct.Struct("<4xIII")  # seq (skipped), sec, nsec, frame_id length
_CDR_HEAD = {"<": struct.Struct("<4xiII"), ">": struct.Struct(">4xiII")}


def _cdr_align(pos: int, n: int) -> int:
    return pos + (-(pos - 4)) % n


def odometry(
    raw: bytes | memoryview, ros1: bool
) -> tuple[int, int, bytes, bytes, tuple[float, ...]]:
    """``nav_msgs/Odometry`` -> (sec, nanosec, frame_id, child_frame_id (raw bytes, a CDR
    string's NUL kept), (px, py, pz, qx, qy, qz, qw)).

    Called once per pose, so written flat (no cursor object): about 1 us per message.
    """
    if ros1:
        sec, nsec, n = _ROS1_HEAD.unpack_from(raw, 0)
        pos = 16 + n
        frame = bytes(raw[16:pos])
        m = _U32["<"].unpack_from(raw, pos)[0]
        child = bytes(raw[pos + 4 : pos + 4 + m])
        return sec, nsec, frame, child, _SEVEN_F64["<"].unpack_from(raw, pos + 4 + m)
    order = "<" if raw[1] == 1 else ">"
    sec, nsec, n = _CDR_HEAD[order].unpack_from(raw, 0)
    pos = _cdr_align(16 + n, 4)
    frame = bytes(raw[16 : 16 + n])
    m = _U32[order].unpack_from(raw, pos)[0]
    child = bytes(raw[pos + 4 : pos + 4 + m])
    pos = _cdr_align(pos + 4 + m, 8)
    return sec, nsec, frame, child, _SEVEN_F64[order].unpack_from(raw, pos)


def frame_name(raw: bytes) -> str:
    """A frame id from its serialised bytes (a CDR string's terminating NUL dropped)."""
    return raw.rstrip(b"\x00").decode("utf-8", errors="replace")


def tf_message(
    raw: bytes | memoryview, ros1: bool
) -> list[tuple[int, int, str, str, tuple[float, ...]]]:
    """``tf2_msgs/TFMessage`` -> [(sec, nanosec, parent, child, (tx, ty, tz, qx, qy, qz, qw))]."""
    d = Decoder(raw, ros1)
    out = []
    for _ in range(d.u32()):
        sec, nsec, parent = d.header()
        child = d.string()
        out.append((sec, nsec, parent, child, d.pose7()))
    return out


def laser_scan(
    raw: bytes | memoryview, ros1: bool
) -> tuple[int, int, str, tuple[float, ...], NDArray[np.float32]]:
    """``sensor_msgs/LaserScan`` -> (sec, nanosec, frame_id, (angle_min, angle_max,
    angle_increment, time_increment, scan_time, range_min, range_max), ranges (a copy))."""
    d = Decoder(raw, ros1)
    sec, nsec, frame = d.header()
    d.align(4)
    params = _SEVEN_F32[d.order].unpack_from(d.buf, d.pos)
    d.pos += 28
    n = d.u32()
    ranges = np.frombuffer(
        d.buf,
        dtype=np.dtype(np.float32).newbyteorder("<" if d.order == "<" else ">"),
        count=n,
        offset=d.pos,
    )
    return sec, nsec, frame, params, ranges.astype(np.float32)


# ---------------------------------------------------------------- batches of equal layout
#
# Consecutive messages of one topic nearly always have the same layout (the same frame names,
# the same number of beams): then the fields sit at the same offsets in every message, and a
# batch is decoded with a few numpy views instead of one Python call per message. A message
# whose header region differs from the batch's first is decoded on its own.


def _stamps(arr: NDArray[np.uint8], order: str) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    sec = arr[:, 4:8].copy().view(order + "i4")[:, 0].astype(np.int64)
    nsec = arr[:, 8:12].copy().view(order + "u4")[:, 0].astype(np.int64)
    return sec, nsec


def seconds(
    sec: NDArray[np.int64], nsec: NDArray[np.int64], fallback_ns: NDArray[np.int64]
) -> NDArray[np.float64]:
    """Header stamps in seconds; the bag's receive time where a stamp is zero (unset)."""
    t = sec + nsec * 1e-9
    unset = (sec == 0) & (nsec == 0)
    if unset.any():
        t[unset] = np.asarray(fallback_ns, dtype=np.float64)[unset] * 1e-9
    return t


def odometry_batch(
    raws: list[bytes | memoryview], t_ns: list[int], ros1: bool
) -> tuple[NDArray[np.float64], set[bytes], set[bytes], NDArray[np.float64]]:
    """Many ``nav_msgs/Odometry``: times (n,) s (see :func:`seconds`), the frame and child
    frame names seen (raw bytes), poses (n, 7), in the order given."""
    n = len(raws)
    sec, nsec = np.empty(n, np.int64), np.empty(n, np.int64)
    poses = np.empty((n, 7))
    frames: set[bytes] = set()
    children: set[bytes] = set()
    done = np.zeros(n, dtype=bool)
    if n:
        groups: dict[tuple[int, int, str], list[int]] = {}
        for i, r in enumerate(raws):
            frame_len = _U32["<" if ros1 or r[1] == 1 else ">"].unpack_from(r, 12)[0]
            groups.setdefault((len(r), frame_len, "<" if ros1 or r[1] == 1 else ">"), []).append(i)
        for (_, _, order), idx in groups.items():
            first = raws[idx[0]]
            s0, n0, frame, child, _ = odometry(first, ros1)
            # offset of the pose: after both strings (and CDR padding)
            pos = 16 + len(frame)
            if not ros1:
                pos = _cdr_align(pos, 4)
            pos += 4 + len(child)
            if not ros1:
                pos = _cdr_align(pos, 8)
            arr = np.frombuffer(b"".join(raws[i] for i in idx), dtype=np.uint8).reshape(
                len(idx), -1
            )
            same = np.all(arr[:, 12:pos] == arr[0, 12:pos], axis=1)
            good = np.asarray(idx)[same]
            sec[good], nsec[good] = _stamps(arr[same], order)
            poses[good] = arr[same, pos : pos + 56].copy().view(order + "f8")
            done[good] = True
            frames.add(frame)
            children.add(child)
    for i in map(int, np.flatnonzero(~done)):
        s, ns, frame, child, pose = odometry(raws[i], ros1)
        sec[i], nsec[i], poses[i] = s, ns, pose
        frames.add(frame)
        children.add(child)
    return seconds(sec, nsec, np.asarray(t_ns, dtype=np.int64)), frames, children, poses


def laser_scan_batch(
    raws: list[bytes | memoryview], t_ns: list[int], ros1: bool
) -> list[
    tuple[
        str,
        NDArray[np.float64],
        NDArray[np.float64],
        list[NDArray[np.float32]] | NDArray[np.float32],
    ]
]:
    """Many ``sensor_msgs/LaserScan``, grouped by layout: [(frame_id, stamps (s,) s (see
    :func:`seconds`), params (s, 7) ``angle_min, angle_max, angle_increment, time_increment,
    scan_time, range_min, range_max``, ranges (s, beams) or a list of (beams_i,) arrays)]."""
    fallback = np.asarray(t_ns, dtype=np.int64)
    groups: dict[tuple[int, int, str], list[int]] = {}
    for i, r in enumerate(raws):
        order = "<" if ros1 or r[1] == 1 else ">"
        groups.setdefault((len(r), _U32[order].unpack_from(r, 12)[0], order), []).append(i)
    out = []
    single: dict[str, list[tuple[int, int, int, tuple[float, ...], NDArray[np.float32]]]] = {}
    for (_, frame_len, order), idx in groups.items():
        pos = 16 + frame_len
        if not ros1:
            pos = _cdr_align(pos, 4)
        arr = np.frombuffer(b"".join(raws[i] for i in idx), dtype=np.uint8).reshape(len(idx), -1)
        count_at = pos + 28
        counts = arr[:, count_at : count_at + 4].copy().view(order + "u4")[:, 0]
        same = np.all(arr[:, 12:pos] == arr[0, 12:pos], axis=1) & (counts == counts[0])
        if same.any():
            g = arr[same]
            beams = int(counts[0])
            sec, nsec = _stamps(g, order)
            stamps = seconds(sec, nsec, fallback[np.asarray(idx)[same]])
            params = g[:, pos : pos + 28].copy().view(order + "f4").astype(np.float64)
            ranges = (
                g[:, count_at + 4 : count_at + 4 + 4 * beams]
                .copy()
                .view(order + "f4")
                .astype(np.float32)
            )
            frame = (
                bytes(arr[0, 16 : 16 + frame_len]).rstrip(b"\x00").decode("utf-8", errors="replace")
            )
            out.append((frame, stamps, params, ranges))
        for i in np.asarray(idx)[~same]:
            s, ns, frame, params1, r1 = laser_scan(raws[i], ros1)
            single.setdefault(frame, []).append((s, ns, int(fallback[i]), params1, r1))
    for frame, items in single.items():
        stamps = seconds(
            np.array([x[0] for x in items]),
            np.array([x[1] for x in items]),
            np.array([x[2] for x in items]),
        )
        out.append(
            (frame, stamps, np.array([x[3] for x in items], np.float64), [x[4] for x in items])
        )
    return out
