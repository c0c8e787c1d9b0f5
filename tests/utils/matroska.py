"""Variable-frame-rate Matroska files, made by retiming one ``cv2.VideoWriter`` wrote.

``cv2.VideoWriter`` only writes constant rates. A phone slows its rate in dim light, and a
browser's recorder writes whatever rate it manages; Matroska (and WebM) store each frame's
time in its block, so rewriting those times in place gives such a file without changing a
single element's size. Element ids and layout: the Matroska specification (EBML).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator

__all__ = ["retime"]

_SEGMENT, _INFO, _CLUSTER = 0x18538067, 0x1549A966, 0x1F43B675
_TIMECODE, _SIMPLE_BLOCK, _DURATION, _CRC32 = 0xE7, 0xA3, 0x4489, 0xBF
_MASTERS = {_SEGMENT, _INFO, _CLUSTER}


def _vint(data: bytes | bytearray, at: int, keep_marker: bool = False) -> tuple[int, int]:
    """(value, length) of the EBML variable-length integer at ``at``."""
    first, length, mask = data[at], 1, 0x80
    while length <= 8 and not first & mask:
        length, mask = length + 1, mask >> 1
    value = first if keep_marker else first & (mask - 1)
    for k in range(1, length):
        value = (value << 8) | data[at + k]
    return value, length


def _children(data: bytes | bytearray, start: int, end: int) -> Iterator[tuple[int, int, int]]:
    """(id, payload start, payload end) of the elements directly inside [start, end)."""
    at = start
    while at < end:
        element, id_length = _vint(data, at, keep_marker=True)
        size, size_length = _vint(data, at + id_length)
        payload = at + id_length + size_length
        stop = end if size == (1 << (7 * size_length)) - 1 else payload + size  # unknown size: to the end
        yield element, payload, stop
        at = stop


def _seal(data: bytearray, start: int, end: int) -> None:
    """Recompute the CRC-32 element of the master whose payload is [start, end), if it has one
    (FFmpeg writes them): the checksum covers the payload after it, little-endian."""
    for element, payload, stop in _children(data, start, end):
        if element == _CRC32:
            data[payload:stop] = struct.pack("<I", zlib.crc32(bytes(data[stop:end])))


def retime(data: bytes, times_ms: list[int]) -> bytes:
    """``data``, a Matroska file of ``len(times_ms)`` frames in SimpleBlocks, with frame k at
    ``times_ms[k]`` milliseconds and the segment's duration set to the last time plus the last
    step. Times must increase, and each cluster's must fit its timecode element's width."""
    out = bytearray(data)
    ((_, segment, segment_end),) = [c for c in _children(out, 0, len(out)) if c[0] == _SEGMENT]
    frame = 0
    for element, start, end in _children(out, segment, segment_end):
        if element == _CLUSTER:
            parts = list(_children(out, start, end))
            ((_, code, code_end),) = [p for p in parts if p[0] == _TIMECODE]
            base = times_ms[frame]
            out[code:code_end] = base.to_bytes(code_end - code, "big")
            for kind, block, _ in parts:
                if kind == _SIMPLE_BLOCK:
                    _, track_length = _vint(out, block)
                    out[block + track_length : block + track_length + 2] = (times_ms[frame] - base).to_bytes(
                        2, "big", signed=True
                    )
                    frame += 1
            _seal(out, start, end)
        elif element == _INFO:
            for kind, value, value_end in _children(out, start, end):
                if kind == _DURATION:
                    last = float(times_ms[-1] + times_ms[-1] - times_ms[-2])
                    out[value:value_end] = struct.pack(">d" if value_end - value == 8 else ">f", last)
            _seal(out, start, end)
    if frame != len(times_ms):
        raise ValueError(f"the file has {frame} frames, not {len(times_ms)}")
    return bytes(out)
