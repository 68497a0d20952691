"""Framing of every fleet message: versioned, checksummed, size-bounded, optionally compressed.

Layout (little endian):  MAGIC(4) | version u16 | flags u16 | header_len u32 | body_len u32 | crc32 u32
                         | header (UTF-8 JSON) | body (arrays back to back, zlib'd when flags & 1)
flags & 4 (codec "lzma"): the header is zlib'd and each array is an LZMA2 stream of its own (its compressed length
is the 4th entry of its header row), so every array is decoded to exactly the size its dtype and shape announce.
The crc32 covers header + body, so any flipped or missing byte is caught before anything is parsed.
The header lists each array as [name, dtype, shape]; arrays follow in that order.
"""
from __future__ import annotations

import json
import lzma
import math
import struct
import sys
import zlib

import numpy as np

from train.snapshot import SCHEMA as SNAPSHOT_SCHEMA

MAGIC = b"SHOL"
MSG_SCHEMA = "shoal-msg/2"  # a snapshot message; 2: only used topics are sent (topic_rows)


_VERSION = 1


PREFIX = struct.Struct("<4sHHIII")


_FLAG_ZLIB = 1


_FLAG_LZMA = 4              # zlib'd header, one LZMA2 stream per array


# a 1 MiB dictionary: messages are small, and preset 9's default 64 MiB one made each encode allocate ~0.7 GB
# (15× slower, the same bytes)
_LZMA_FILTERS = [{"id": lzma.FILTER_LZMA2, "preset": 9 | lzma.PRESET_EXTREME, "dict_size": 1 << 20}]


_MAX_HEADER = 1 << 20       # a compressed header inflates to at most this


FLAG_SIGNED = 2            # a tag follows the body: HMAC up, Ed25519 down (train/fleet/auth.py)


DEFAULT_MAX_BYTES = 4 << 20


_INFLATE_RATIO = 8          # a zlib body may inflate to this many times the message bound, no more


_MAX_ARRAYS = 32            # arrays one message may list (a snapshot has at most 16)


_DTYPES = {np.dtype(k + str(n)).str for k in "uif" for n in (1, 2, 4, 8) if k + str(n) != "f1"}   # '<f4', '|u1', …


class MessageError(ValueError):
    """A message a node must reject; `reason` is the counter it is filed under."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def pack_message(header: dict, arrays: dict[str, np.ndarray], deflate: bool = False, codec: str = "zlib") -> bytes:
    """Frame a header and named arrays (no validation: also used by tests to build bad messages)."""
    raw = [np.ascontiguousarray(a).tobytes() for a in arrays.values()]
    if deflate and codec == "lzma":
        parts = [lzma.compress(b, format=lzma.FORMAT_RAW, filters=_LZMA_FILTERS) for b in raw]
        rows = [[k, a.dtype.str, list(a.shape), len(c)] for (k, a), c in zip(arrays.items(), parts)]
        hb = zlib.compress(json.dumps(dict(header, arrays=rows), separators=(",", ":")).encode(), 9)
        body, flags = b"".join(parts), _FLAG_LZMA
    else:
        rows = [[k, a.dtype.str, list(a.shape)] for k, a in arrays.items()]
        hb = json.dumps(dict(header, arrays=rows), separators=(",", ":")).encode()
        body = zlib.compress(b"".join(raw), 6) if deflate else b"".join(raw)
        flags = _FLAG_ZLIB if deflate else 0
    crc = zlib.crc32(hb + body)
    return PREFIX.pack(MAGIC, _VERSION, flags, len(hb), len(body), crc) + hb + body


def _unlzma(data: bytes, size: int) -> bytes:
    """One array's LZMA2 stream, which must decode to exactly `size` bytes (never more: no bomb)."""
    if size < 0:
        raise ValueError(f"negative array size {size}")
    d = lzma.LZMADecompressor(format=lzma.FORMAT_RAW, filters=_LZMA_FILTERS)
    out = d.decompress(data, max_length=size + 1)
    if len(out) != size or not d.eof or d.unused_data:
        raise ValueError(f"an LZMA array decodes to {len(out)} bytes, not the {size} its shape announces")
    return out


def inflate(body: bytes, limit: int) -> bytes:
    """zlib-decompress at most `limit` bytes: a tiny message must not inflate into gigabytes (zlib bomb)."""
    d = zlib.decompressobj()
    out = d.decompress(body, min(limit, sys.maxsize - 1) + 1)  # one byte past the bound tells it is too large
    if len(out) > limit or d.unconsumed_tail:
        raise MessageError("oversized", f"body inflates past the {limit}-byte bound")
    if not d.eof or d.unused_data:
        raise ValueError("incomplete zlib stream or trailing bytes after it")
    return out


def _array_rows(header: dict, per_array: bool) -> list[tuple[str, np.dtype, list[int], int | None]]:
    """The header's [name, dtype, shape(, compressed bytes)] rows, checked: bad_header for a wrong type,
    oversized past MAX_ARRAYS, malformed for a dtype that is not a plain number, a negative size or a repeated
    name. Each row: (name, dtype, shape, compressed bytes or None)."""
    rows = header.get("arrays")
    if not isinstance(rows, list):
        raise MessageError("bad_header", f"header field 'arrays' must be a list, got {rows!r:.60}")
    if len(rows) > _MAX_ARRAYS:
        raise MessageError("oversized", f"{len(rows)} arrays (at most {_MAX_ARRAYS})")
    out = []
    for row in rows:
        if not (isinstance(row, list) and len(row) == 3 + per_array and all(isinstance(x, str) for x in row[:2])
                and isinstance(row[2], list) and all(is_int(x) for x in row[2] + row[3:])):
            raise MessageError("bad_header", f"array row {row!r:.80} is not [name, dtype, [ints]"
                               + (", compressed bytes]" if per_array else "]"))
        name, dt, shape = row[:3]
        if dt not in _DTYPES:
            raise ValueError(f"array {name} has dtype {dt!r}, not a plain number")
        if any(x < 0 for x in shape) or any(x < 0 for x in row[3:]):   # a negative size would lift the bounds
            raise ValueError(f"array {name} has a negative size {row[2:]}")
        out.append((name, np.dtype(dt), shape, row[3] if per_array else None))
    if len({r[0] for r in out}) != len(out):
        raise ValueError("an array name is repeated")
    return out


def is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def unpack_message(data: bytes, max_bytes: int = DEFAULT_MAX_BYTES, max_body: int | None = None,
                   schemas: tuple = (MSG_SCHEMA, SNAPSHOT_SCHEMA)) -> tuple[dict, dict[str, np.ndarray]]:
    """Check size, magic, version, lengths, checksum and schema; return (header, arrays).
    A zlib body may inflate to `max_body` bytes (default INFLATE_RATIO × max_bytes). `schemas`: the header's
    (schema, snapshot_schema) this reader takes (snapshot_schema None for messages that carry no snapshot), or a list
    of such pairs."""
    if len(data) > max_bytes:
        raise MessageError("oversized", f"{len(data)} bytes > limit {max_bytes}")
    if len(data) < PREFIX.size:
        raise MessageError("truncated", f"{len(data)} bytes, shorter than the {PREFIX.size}-byte prefix")
    magic, version, flags, hlen, blen, crc = PREFIX.unpack_from(data)
    if magic != MAGIC:
        raise MessageError("wrong_schema", f"magic {magic!r} is not {MAGIC!r}")
    if version != _VERSION:
        raise MessageError("wrong_schema", f"wire version {version}, this node reads {_VERSION}")
    if len(data) != PREFIX.size + hlen + blen:
        kind = "truncated" if len(data) < PREFIX.size + hlen + blen else "malformed"
        raise MessageError(kind, f"{len(data)} bytes but prefix announces {PREFIX.size + hlen + blen}")
    payload = data[PREFIX.size:]
    if zlib.crc32(payload) != crc:
        raise MessageError("checksum", "crc32 mismatch")
    try:
        per_array = bool(flags & _FLAG_LZMA)
        header = json.loads((inflate(payload[:hlen], _MAX_HEADER) if per_array else payload[:hlen]).decode())
        body = payload[hlen:]
        bound = _INFLATE_RATIO * max_bytes if max_body is None else max_body
        if flags & _FLAG_ZLIB:
            body = inflate(body, bound)
        if (header.get("schema"), header.get("snapshot_schema")) not in (
                [tuple(x) for x in schemas] if isinstance(schemas, list) else [tuple(schemas)]):
            raise MessageError("wrong_schema", f"schema {header.get('schema')!r}/{header.get('snapshot_schema')!r}")
        arrays, off, total = {}, 0, 0
        for name, dt, shape, m in _array_rows(header, per_array):
            n = math.prod(shape) * dt.itemsize   # Python ints: a product of huge dimensions cannot wrap
            total += n
            if total > bound:
                raise MessageError("oversized", f"arrays announce more than the {bound}-byte bound")
            m = n if m is None else m   # bytes this array takes in the body
            if off + m > len(body):
                raise ValueError(f"array {name} runs past the body")
            raw = _unlzma(body[off:off + m], n) if per_array else body
            arrays[name] = np.frombuffer(raw, dtype=dt, count=n // dt.itemsize,
                                         offset=0 if per_array else off).reshape(shape)
            off += m
        if off != len(body):
            raise ValueError(f"{len(body) - off} trailing body bytes")
    except MessageError:
        raise
    except Exception as e:  # json, zlib, dtype and shape errors all mean a malformed message
        raise MessageError("malformed", f"{type(e).__name__}: {e}") from None
    return header, arrays
