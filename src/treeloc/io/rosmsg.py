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
        d.buf, dtype=np.dtype(np.float32).newbyteorder(d.order), count=n, offset=d.pos
    )
    return sec, nsec, frame, params, ranges.astype(np.float32)
