"""The downlink message: the team topics as robots receive them.

The same framing as a snapshot (framing.py), schema `shoal-team/2`: each team topic's word distribution in the log8
code of the uplink descriptors (8 bits per word, ±3.2 % relative, one float32 scale per topic), word-major,
deflated — a quarter of float32, so a round fits an acoustic modem's token bucket. With the node's colour translation
on (docs/decisions/colour-translation.md) the message is `shoal-team/3`: the same topics, the colour blocks' sizes
and, per robot named in `translated`, its channels' entries in log8 (a row of B² codes per block, rows renormalised
on decoding), so each robot re-infers its cells in the team's colour words. A robot that reads only /2 refuses /3
(wrong_schema) rather than re-inferring on words it has not translated.
"""
from __future__ import annotations

import numpy as np

from train.fleet.framing import MessageError, pack_message, unpack_message
from train.fleet.limits import TEAM_FIELDS, TEAM_OPTIONAL, FleetLimits, bounded, check_types
from train.fleet.values import log8_decode, log8_encode
from train.teamtopics import TeamTopics, floored_distributions

TEAM_SCHEMA = "shoal-team/2"
TRANSLATED_SCHEMA = "shoal-team/3"
MAX_COLOUR_BLOCKS = 8   # the vocabulary has two (hue + grey, intensity)
MAX_COLOUR_BIN = 64     # words in one colour block (the vocabulary's: 13 and 8); a channel is B × B


def team_codes(team: TeamTopics) -> dict[str, np.ndarray]:
    """The downlink body: log8 codes of each topic over its largest value, word-major (V, m), and those scales;
    with translations, `ct_log8` (robots, Σ B²): each robot's channels, row-major, block after block."""
    tw = team.topic_word.astype(np.float64)
    scale = np.maximum(tw.max(axis=1), 1e-30)
    out = {"tw_log8_t": np.ascontiguousarray(log8_encode(tw / scale[:, None]).T), "tw_scale": scale.astype(np.float32)}
    if team.translations:
        out["ct_log8"] = np.stack([log8_encode(np.concatenate([np.asarray(T, np.float64).ravel() for T in ts]))
                                   for ts in team.translations.values()])
    return out


def _topics_from_codes(codes: np.ndarray, scale: np.ndarray) -> np.ndarray:
    return floored_distributions(log8_decode(codes).T * scale.astype(np.float64)[:, None])


def _translations_from_codes(codes: np.ndarray, bins: tuple[int, ...], robots: list[str]
                             ) -> dict[str, tuple[np.ndarray, ...]]:
    """Each robot's channels, every row renormalised (an all-zero row cannot be a channel's: malformed)."""
    out, values = {}, log8_decode(codes)
    for robot, row in zip(robots, values):
        ts, off = [], 0
        for b in bins:
            T = row[off:off + b * b].reshape(b, b)
            off += b * b
            sums = T.sum(axis=1, keepdims=True)
            if not (sums > 0).all():
                raise MessageError("malformed", f"robot {robot!r}: a colour channel's row is all zero")
            ts.append(T / sums)
        out[robot] = tuple(ts)
    return out


def as_received(team: TeamTopics) -> TeamTopics:
    """The team topics as a robot decodes them from the downlink (what its re-inference uses)."""
    a = team_codes(team)
    translations = (_translations_from_codes(a["ct_log8"], team.colour_bins, list(team.translations))
                    if team.translations else {})
    return TeamTopics(team.round, team.vocab_hash, _topics_from_codes(a["tw_log8_t"], a["tw_scale"]),
                      team.colour_bins if translations else (), translations)


def encode_team(team: TeamTopics, mission: str) -> bytes:
    header = {"schema": TEAM_SCHEMA, "mission": mission, "round": int(team.round), "vocab_hash": team.vocab_hash}
    if team.translations:
        header.update(schema=TRANSLATED_SCHEMA, colour_bins=[int(b) for b in team.colour_bins],
                      translated=list(team.translations))
    return pack_message(header, team_codes(team), deflate=True)


def decode_team(data: bytes, mission: str, limits: FleetLimits = FleetLimits(),
                vocab_size: int | None = None, robot: str | None = None) -> TeamTopics:
    """MessageError (with its counter reason) for anything a robot must not use; V must be the mission's
    (`vocab_size`, when known) and the round's size within `limits`. `robot`: decode only that robot's colour
    channels (a robot needs no other's), else every robot's."""
    header, arrays = unpack_message(data, max_body=limits.max_body_bytes,
                                    schemas=[(TEAM_SCHEMA, None), (TRANSLATED_SCHEMA, None)])
    check_types(header, TEAM_FIELDS, TEAM_OPTIONAL)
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
    bins, translations = _checked_translation_header(header, arrays, codes.shape[0], limits)
    if translations is not None:
        robots = header["translated"]
        if robot is not None:
            rows = [i for i, r in enumerate(robots) if r == robot]
            translations, robots = translations[rows], [robot] * len(rows)
        translations = _translations_from_codes(translations, bins, robots)
    return TeamTopics(header["round"], header["vocab_hash"], _topics_from_codes(codes, scale), bins,
                      translations or {})


def _checked_translation_header(header: dict, arrays: dict, V: int, limits: FleetLimits
                                ) -> tuple[tuple[int, ...], np.ndarray | None]:
    """A /3 message's colour bins and codes, every size bounded before anything is read; /2 carries neither."""
    named = [k for k in ("colour_bins", "translated") if k in header] + (["ct_log8"] if "ct_log8" in arrays else [])
    if header["schema"] == TEAM_SCHEMA:
        if named:
            raise MessageError("malformed", f"{TEAM_SCHEMA} carries no colour translations ({', '.join(named)})")
        return (), None
    if len(named) != 3:
        raise MessageError("malformed", f"{TRANSLATED_SCHEMA} needs colour_bins, translated and ct_log8")
    bins, robots, ct = header["colour_bins"], header["translated"], arrays["ct_log8"]
    bounded("colour blocks", len(bins), 1, MAX_COLOUR_BLOCKS)
    bounded("words of a colour block", max(bins), 1, MAX_COLOUR_BIN)
    if min(bins) < 1 or sum(bins) > V:
        raise MessageError("malformed", f"colour bins {bins} do not fit a vocabulary of {V} words")
    bounded("translated robots", len(robots), 1, limits.max_team_robots)
    if len(set(robots)) != len(robots):
        raise MessageError("malformed", "a robot is named twice among the translated")
    if ct.dtype != np.uint8 or ct.shape != (len(robots), sum(b * b for b in bins)):
        raise MessageError("malformed", f"colour channels must be {len(robots)}×{sum(b * b for b in bins)} log8 "
                           f"codes, got {ct.dtype} {ct.shape}")
    return tuple(int(b) for b in bins), ct
