"""What a message may state: the fleet's size limits (`FleetLimits`, the fleet config's `limits`) and the header
schema (each field's type), both checked before anything is allocated or looped over.

A stated size over a limit is `oversized`; a field missing or of the wrong type is `bad_header`; a value out of
its range (a negative size, an unknown kind) is `malformed`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

from data.config_dicts import config_from_dict
from train.fleet.framing import MessageError, is_int


@dataclass(frozen=True)
class FleetLimits:
    """Per message. Defaults: ~10× the largest honest maps measured (102k cells, K = 16; V = 277 by 59×) and
    within the wire's own integer widths; a message at every limit costs ~0.2 GB and < 1 s to decode and cache."""
    max_topics: int = 256            # K (θ indices travel as uint8 up to 256)
    max_vocab: int = 1 << 14         # V: 59 × the default 277 words (K × V ≤ 4M: 16 MiB of float32)
    max_cells: int = 1 << 20         # cells of one decoded map (a coarse map's masks included)
    max_map_values: int = 1 << 24    # cells × K of one decoded map (θ is dense: 64 MiB of float32)
    max_body_bytes: int = 32 << 20   # what a compressed body (or its LZMA arrays) may decode to
    max_team_topics: int = 4096      # topics of one team-topics round (the downlink)
    max_team_robots: int = 4096      # robots whose colour translations one round carries

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if not is_int(v) or v < 1:
                raise ValueError(f"limits.{f.name} must be a positive integer, got {v!r}")

    @classmethod
    def from_dict(cls, d: dict) -> "FleetLimits":
        return config_from_dict(cls, d, "limits")


def is_number(v) -> bool:
    return is_int(v) or (isinstance(v, float) and math.isfinite(v))


def _is_key(v) -> bool:
    return isinstance(v, list) and len(v) == 3 and all(is_int(x) for x in v)


_TYPES = {"int": is_int, "number": is_number, "str": lambda v: isinstance(v, str),
         "object": lambda v: isinstance(v, dict), "3 ints": _is_key,
         "ints": lambda v: isinstance(v, list) and all(is_int(x) for x in v),
         "strs": lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v)}
SNAPSHOT_FIELDS = {"schema": "str", "snapshot_schema": "str", "mission": "str", "robot": "str", "instance": "str",
                   "epoch": "int", "seq": "int", "kind": "str", "base_seq": "int", "frame_index": "int",
                   "t": "number", "vocab_hash": "str", "cell_size": "number", "K": "int", "V": "int"}
_SNAPSHOT_OPTIONAL = {"extra": "object", "key_first": "3 ints", "key_origin": "3 ints", "wt_scale": "number",
                     "map_stride": "int", "blocks": "int", "team_round": "int"}
TEAM_FIELDS = {"schema": "str", "mission": "str", "round": "int", "vocab_hash": "str"}
TEAM_OPTIONAL = {"colour_bins": "ints", "translated": "strs"}


def check_types(h: dict, required: dict, optional: dict | None = None) -> None:
    """bad_header unless every required field is there and every known field has its type."""
    for name, kind in {**required, **(optional or {})}.items():
        if name not in h:
            if name in required:
                raise MessageError("bad_header", f"header field {name!r} is missing")
        elif not _TYPES[kind](h[name]):
            raise MessageError("bad_header", f"header field {name!r} must be {kind}, got {h[name]!r:.60}")


def bounded(name: str, value: int, lo: int, hi: int) -> int:
    """`value` if lo ≤ value ≤ hi; oversized above, malformed below."""
    if value > hi:
        raise MessageError("oversized", f"{name} = {value} is over the limit {hi}")
    if value < lo:
        raise MessageError("malformed", f"{name} = {value} is below {lo}")
    return value


def check_snapshot_header(h: dict, limits: FleetLimits) -> None:
    """A snapshot header's schema and stated sizes, before its arrays are touched."""
    check_types(h, SNAPSHOT_FIELDS, _SNAPSHOT_OPTIONAL)
    if h["kind"] not in ("key", "delta"):
        raise MessageError("malformed", f"kind {h['kind']!r} is neither key nor delta")
    bounded("K", h["K"], 1, limits.max_topics)
    bounded("V", h["V"], 1, limits.max_vocab)
    if not h["cell_size"] > 0:
        raise MessageError("malformed", f"cell size {h['cell_size']} is not positive")
    if "blocks" in h:
        bounded("blocks", h["blocks"], 0, limits.max_cells)
