"""Variable-frame-rate MP4 files, made by retiming one ``cv2.VideoWriter`` wrote.

``cv2.VideoWriter`` writes constant rates, with the ``moov`` box after the media data.
An MP4 keeps each frame's duration in the ``stts`` table, so writing one entry per frame
gives a variable-rate file; putting ``moov`` first (as a phone's or an editor's "fast
start" export does, and shifting the chunk offsets by its size) makes a file that still
opens when its tail is cut. Box layout: ISO/IEC 14496-12.
"""

from __future__ import annotations

import struct

__all__ = ["retime_fast_start"]

_CONTAINERS = {b"moov", b"trak", b"mdia", b"minf", b"stbl"}
Box = tuple[bytes, "bytes | list[Box]"]


def _parse(data: bytes) -> list[Box]:
    boxes: list[Box] = []
    at = 0
    while at < len(data):
        size, kind = struct.unpack(">I4s", data[at : at + 8])
        if size < 8:
            raise ValueError(f"box {kind!r} at {at} has size {size}; only 32-bit sizes are handled")
        payload = data[at + 8 : at + size]
        boxes.append((kind, _parse(payload) if kind in _CONTAINERS else payload))
        at += size
    return boxes


def _serialize(boxes: list[Box]) -> bytes:
    out = bytearray()
    for kind, body in boxes:
        payload = _serialize(body) if isinstance(body, list) else body
        out += struct.pack(">I4s", 8 + len(payload), kind) + payload
    return bytes(out)


def _find(boxes: list[Box], *path: bytes) -> list[Box]:
    for kind in path:
        (boxes,) = [body for k, body in boxes if k == kind]  # type: ignore[misc]
    return boxes


def _set_duration(payload: bytes, offset_v0: int, value: int) -> bytes:
    if payload[0] != 0:
        raise ValueError("only version-0 headers are handled")
    return payload[:offset_v0] + struct.pack(">I", value) + payload[offset_v0 + 4 :]


def retime_fast_start(data: bytes, times_s: list[float]) -> bytes:
    """``data``, an MP4 of ``len(times_s)`` frames from ``cv2.VideoWriter``, with frame k at
    ``times_s[k]`` seconds (the last one lasting as long as the step before it), the
    headers' durations set to match, the edit list dropped and ``moov`` moved before
    ``mdat``. Times must increase."""
    top = _parse(data)
    moov = _find(top, b"moov")
    trak = _find(moov, b"trak")
    mdia = _find(trak, b"mdia")
    stbl = _find(mdia, b"minf", b"stbl")
    mdhd = next(i for i, (k, _) in enumerate(mdia) if k == b"mdhd")
    media_scale = struct.unpack(">I", mdia[mdhd][1][12:16])[0]
    mvhd = next(i for i, (k, _) in enumerate(moov) if k == b"mvhd")
    movie_scale = struct.unpack(">I", moov[mvhd][1][12:16])[0]
    ticks = [round(t * media_scale) for t in times_s]
    deltas = [b - a for a, b in zip(ticks, ticks[1:])]
    deltas.append(deltas[-1])
    if min(deltas) <= 0:
        raise ValueError("times must increase")
    stts = next(i for i, (k, _) in enumerate(stbl) if k == b"stts")
    old_count = sum(
        struct.unpack(">II", stbl[stts][1][8 + 8 * e : 16 + 8 * e])[0]
        for e in range(struct.unpack(">I", stbl[stts][1][4:8])[0])
    )
    if old_count != len(times_s):
        raise ValueError(f"the file has {old_count} frames, not {len(times_s)}")
    stbl[stts] = (
        b"stts",
        b"\0\0\0\0" + struct.pack(">I", len(deltas)) + b"".join(struct.pack(">II", 1, d) for d in deltas),
    )
    media_duration = sum(deltas)
    movie_duration = round(media_duration * movie_scale / media_scale)
    mdia[mdhd] = (b"mdhd", _set_duration(mdia[mdhd][1], 16, media_duration))
    moov[mvhd] = (b"mvhd", _set_duration(moov[mvhd][1], 16, movie_duration))
    tkhd = next(i for i, (k, _) in enumerate(trak) if k == b"tkhd")
    trak[tkhd] = (b"tkhd", _set_duration(trak[tkhd][1], 20, movie_duration))
    trak[:] = [(k, body) for k, body in trak if k != b"edts"]

    # moov first: every chunk offset moves by moov's size.
    ordered = [box for box in top if box[0] != b"moov"]
    mdat_at = next(i for i, (k, _) in enumerate(ordered) if k == b"mdat")
    moov_size = len(_serialize([(b"moov", moov)]))
    stco = next(i for i, (k, _) in enumerate(stbl) if k == b"stco")
    body = stbl[stco][1]
    count = struct.unpack(">I", body[4:8])[0]
    offsets = struct.unpack(f">{count}I", body[8 : 8 + 4 * count])
    stbl[stco] = (b"stco", body[:8] + struct.pack(f">{count}I", *(o + moov_size for o in offsets)))
    ordered.insert(mdat_at, (b"moov", moov))
    return _serialize(ordered)
