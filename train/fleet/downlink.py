"""The downlink message: the team topics as robots receive them.

The same framing as a snapshot (framing.py), schema `shoal-team/2`: each team topic's word distribution in the log8
code of the uplink descriptors (8 bits per word, ±3.2 % relative, one float32 scale per topic), word-major,
deflated — a quarter of float32, so a round fits an acoustic modem's token bucket.
"""
from __future__ import annotations

import numpy as np

from train.fleet.framing import MessageError, pack_message, unpack_message
from train.fleet.limits import TEAM_FIELDS, FleetLimits, bounded, check_types
from train.fleet.values import log8_decode, log8_encode
from train.teamtopics import TeamTopics, floored_distributions

TEAM_SCHEMA = "shoal-team/2"


def team_codes(team: TeamTopics) -> dict[str, np.ndarray]:
    """The downlink body: log8 codes of each topic over its largest value, word-major (V, m), and those scales."""
    tw = team.topic_word.astype(np.float64)
    scale = np.maximum(tw.max(axis=1), 1e-30)
    return {"tw_log8_t": np.ascontiguousarray(log8_encode(tw / scale[:, None]).T), "tw_scale": scale.astype(np.float32)}


def _topics_from_codes(codes: np.ndarray, scale: np.ndarray) -> np.ndarray:
    return floored_distributions(log8_decode(codes).T * scale.astype(np.float64)[:, None])


def as_received(team: TeamTopics) -> TeamTopics:
    """The team topics as a robot decodes them from the downlink (what its re-inference uses)."""
    a = team_codes(team)
    return TeamTopics(team.round, team.vocab_hash, _topics_from_codes(a["tw_log8_t"], a["tw_scale"]))


def encode_team(team: TeamTopics, mission: str) -> bytes:
    header = {"schema": TEAM_SCHEMA, "mission": mission, "round": int(team.round), "vocab_hash": team.vocab_hash}
    return pack_message(header, team_codes(team), deflate=True)


def decode_team(data: bytes, mission: str, limits: FleetLimits = FleetLimits(),
                vocab_size: int | None = None) -> TeamTopics:
    """MessageError (with its counter reason) for anything a robot must not use; V must be the mission's
    (`vocab_size`, when known) and the round's size within `limits`."""
    header, arrays = unpack_message(data, max_body=limits.max_body_bytes, schemas=(TEAM_SCHEMA, None))
    check_types(header, TEAM_FIELDS)
    if header["mission"] != mission:
        raise MessageError("wrong_mission", f"mission {header['mission']!r} is not {mission!r}")
    codes, scale = arrays.get("tw_log8_t"), arrays.get("tw_scale")
    if (codes is None or scale is None or codes.dtype != np.uint8 or codes.ndim != 2 or codes.shape[1] == 0
            or scale.shape != (codes.shape[1],) or not np.isfinite(scale).all() or (scale <= 0).any()
            or not codes.any(axis=0).all()):
        raise MessageError("malformed", "team topics must be V×m log8 codes (no empty topic) with m positive scales")
    bounded("team topics", codes.shape[1], 1, limits.max_team_topics)
    bounded("V", codes.shape[0], 1, limits.max_vocab)
    if vocab_size is not None and codes.shape[0] != vocab_size:
        raise MessageError("wrong_vocab_size", f"team topics over {codes.shape[0]} words, not the mission's "
                           f"{vocab_size}")
    return TeamTopics(header["round"], header["vocab_hash"], _topics_from_codes(codes, scale))
