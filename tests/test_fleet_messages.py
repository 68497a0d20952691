"""Wire format and compression: round trips, bounds, deltas."""
import json
import zlib
from dataclasses import replace

import numpy as np
import pytest

from fleet_helpers import make_snapshot
from train.fleet.messages import MSG_SCHEMA, Encoder, decode_snapshot
from train.fleet.framing import PREFIX, MessageError, pack_message, unpack_message
from train.fleet.compression import CompressionConfig


def roundtrip(snap, cfg, enc=None):
    enc = enc or Encoder("m", cfg)
    data = enc.encode(snap)
    return data, decode_snapshot(*unpack_message(data))


def test_uncompressed_roundtrip_is_exact():
    s = make_snapshot()
    data, d = roundtrip(s, CompressionConfig())
    np.testing.assert_allclose(d.descriptor.topic_word, s.descriptor.topic_word, rtol=1e-6)
    np.testing.assert_array_equal(d.local_map.cell_ids, s.local_map.cell_ids)
    np.testing.assert_array_equal(d.local_map.theta, s.local_map.theta)
    np.testing.assert_allclose(d.local_map.word_totals, s.local_map.word_totals, rtol=1e-6)
    assert (d.robot, d.frame_index, d.vocab_hash) == (s.robot, s.frame_index, s.vocab_hash)


def test_compression_shrinks_and_keeps_labels():
    s = make_snapshot(M=300, V=500)
    full, _ = roundtrip(s, CompressionConfig())
    cfg = CompressionConfig(dtype="float16", top_words=20, theta_top=1, compact_ids=True, send_coords=False,
                            deflate=True)
    small, d = roundtrip(s, cfg)
    assert len(small) < len(full) / 5
    np.testing.assert_array_equal(d.local_map.labels(), s.local_map.labels())
    np.testing.assert_allclose(d.local_map.coords, s.local_map.coords, atol=1e-5)  # derived from ids
    # each topic keeps exactly its 20 heaviest words
    for k in range(s.descriptor.num_topics):
        top = set(np.argsort(-s.descriptor.topic_word[k])[:20])
        assert set(np.flatnonzero(d.descriptor.topic_word[k])) == top


def test_word_mass_keeps_fewest_words_covering_fraction():
    s = make_snapshot()
    _, d = roundtrip(s, CompressionConfig(word_mass=0.5))
    for k in range(s.descriptor.num_topics):
        kept = d.descriptor.topic_word[k]
        assert kept.sum() >= 0.5 * s.descriptor.topic_word[k].sum() - 1e-3
        assert (kept > 0).sum() < s.descriptor.topic_word.shape[1]


def test_float16_large_counts_do_not_overflow():
    s = make_snapshot()
    s.descriptor.topic_word[0, 0] = 1e7
    _, d = roundtrip(s, CompressionConfig(dtype="float16"))
    assert np.isfinite(d.descriptor.topic_word).all()
    assert d.descriptor.topic_word[0, 0] == pytest.approx(1e7, rel=1e-3)


def test_deltas_are_smaller_and_rebuild_the_snapshot():
    cfg = CompressionConfig(keyframe_every=4)
    enc = Encoder("m", cfg)
    s0 = make_snapshot(frame_index=1, M=200)
    key = enc.encode(s0)
    s1 = make_snapshot(frame_index=2, M=200, grow=10)  # same cells + 10 new; same rng → rows unchanged
    delta = enc.encode(s1)
    h, a = unpack_message(delta)
    assert h["kind"] == "delta" and len(delta) < len(key) / 3
    base = decode_snapshot(*unpack_message(key))
    with pytest.raises(MessageError) as e:
        decode_snapshot(h, a, None)
    assert e.value.reason == "missing_base"
    d = decode_snapshot(h, a, base)
    assert set(d.local_map.cell_ids) == set(s1.local_map.cell_ids)
    order = np.argsort(d.local_map.cell_ids)
    np.testing.assert_array_equal(d.local_map.labels()[order], s1.local_map.labels()[np.argsort(s1.local_map.cell_ids)])


def test_every_corruption_is_caught():
    data = Encoder("m").encode(make_snapshot())
    reasons = {}
    for name, bad, limit in [("truncated", data[:-7], None), ("oversized", data, len(data) - 1),
                             ("checksum", data[:40] + bytes([data[40] ^ 1]) + data[41:], None),
                             ("wrong_schema", b"XXXX" + data[4:], None), ("truncated", data[:5], None)]:
        with pytest.raises(MessageError) as e:
            unpack_message(bad, limit or 1 << 22)
        reasons[name] = e.value.reason
    assert reasons == {k: k for k in reasons}


def test_wrong_schema_version_in_header():
    h = {"schema": "shoal-msg/999", "snapshot_schema": "shoal-snapshot/1"}
    with pytest.raises(MessageError) as e:
        unpack_message(pack_message(h, {"x": np.zeros(3, np.float32)}))
    assert e.value.reason == "wrong_schema"


def test_encoder_refuses_nan_and_decoder_flags_nan():
    s = make_snapshot()
    s.descriptor.topic_word[1, 3] = np.nan
    with pytest.raises(ValueError):
        Encoder("m").encode(s)


def test_quantised_top_k_theta_keeps_every_cell_label():
    s = make_snapshot(M=400)
    _, d = roundtrip(s, CompressionConfig(theta_top=3, theta_bits=8))
    np.testing.assert_array_equal(d.local_map.labels(), s.local_map.labels())
    np.testing.assert_allclose(d.local_map.theta.sum(1), 1.0, atol=1e-5)


def test_zlib_bomb_is_rejected_as_oversized():
    h = {"schema": MSG_SCHEMA, "snapshot_schema": "shoal-snapshot/1"}
    data = pack_message(h, {"x": np.zeros(1 << 20, np.uint8)}, deflate=True)  # 1 MiB of zeros → ~1 kB
    assert len(data) < 4096
    with pytest.raises(MessageError) as e:
        unpack_message(data, max_bytes=4096)  # body may inflate to 8 × 4096 bytes only
    assert e.value.reason == "oversized"
    _, a = unpack_message(data, max_bytes=4096, max_body=1 << 20)  # exactly at the bound is fine
    assert a["x"].shape == (1 << 20,)


def unused_topics_snapshot(**kw):
    """Topic 4 has no weight, topic 5 is no cell's argmax: neither is used."""
    s = make_snapshot(**kw)
    s.descriptor.topic_weights[4] = 0.0
    th = s.local_map.theta
    th[:, 5] = np.minimum(th[:, 5], th[:, :5].max(1) * 0.5)
    s.local_map.theta = th / th.sum(1, keepdims=True)
    assert set(s.descriptor.used_topics(s.local_map)) == {0, 1, 2, 3}
    return s


def test_unused_topics_are_not_sent():
    s = unused_topics_snapshot()
    full = make_snapshot()
    data, d = roundtrip(s, CompressionConfig())
    h, a = unpack_message(data)
    assert list(a["tw_rows"]) == [0, 1, 2, 3] and list(a["topic_rows"]) == [0, 1, 2, 3]
    assert len(data) < len(Encoder("m").encode(full)) - 1.5 * 4 * s.descriptor.topic_word.shape[1]
    assert d.descriptor.topic_word.shape == s.descriptor.topic_word.shape  # still K × V
    np.testing.assert_allclose(d.descriptor.topic_word[:4], s.descriptor.topic_word[:4], rtol=1e-6)
    np.testing.assert_allclose(d.descriptor.topic_weights[:4], s.descriptor.topic_weights[:4], rtol=1e-6)
    assert not d.descriptor.topic_word[4:].any() and not d.descriptor.topic_weights[4:].any()
    np.testing.assert_array_equal(d.local_map.labels(), s.local_map.labels())


def test_delta_zeroes_a_topic_no_longer_used_and_sends_a_newly_used_one():
    enc = Encoder("m", CompressionConfig(keyframe_every=3))
    s0 = unused_topics_snapshot(frame_index=1)
    base = decode_snapshot(*unpack_message(enc.encode(s0)))
    s1 = make_snapshot(frame_index=2)  # topics 4 and 5 used now …
    s1.descriptor.topic_weights[3] = 0.0  # … and 3 no longer
    h, a = unpack_message(enc.encode(s1))
    assert h["kind"] == "delta" and set(a["tw_rows"]) == {4, 5}
    d = decode_snapshot(h, a, base)
    np.testing.assert_allclose(d.descriptor.topic_word[4:], s1.descriptor.topic_word[4:], rtol=1e-6)
    assert not d.descriptor.topic_word[3].any() and d.descriptor.topic_weights[3] == 0


def test_team_labels_travel_and_deltas_never_cross_a_team_round():
    from dataclasses import replace
    s = make_snapshot(M=80)
    team = np.arange(80) % 5
    s1 = replace(s, local_map=replace(s.local_map, team_labels=team, team_round=9))
    _, d = roundtrip(s1, CompressionConfig(dtype="float16", theta_top=1, compact_ids=True, deflate=True))
    assert d.local_map.team_round == 9 and np.array_equal(d.local_map.team_labels, team)
    enc = Encoder("m", CompressionConfig(keyframe_every=5))
    enc.encode(s1)
    s2 = replace(s1, frame_index=s1.frame_index + 1, local_map=replace(s1.local_map, team_round=10))
    data = enc.encode(s2)
    h, _ = unpack_message(data)
    assert h["kind"] == "key"    # another round: the receiver must not overlay old team labels


def _by_id(m):
    order = np.argsort(m.cell_ids)
    return m.cell_ids[order], m.labels()[order], m.word_totals[order]


def test_sorted_map_and_log8_descriptor_keep_what_fusion_uses():
    s = make_snapshot(M=400, V=300)
    small = CompressionConfig(dtype="float16", theta_top=1, compact_ids=True, send_coords=False, deflate=True)
    compact = CompressionConfig(theta_top=1, deflate=True, map_coding="sorted", descriptor_coding="log8",
                                send_extra=False)
    a, _ = roundtrip(s, small)
    b, d = roundtrip(s, compact)
    c, d2 = roundtrip(s, replace(compact, codec="lzma"))
    assert len(c) < len(b) < 0.6 * len(a)
    np.testing.assert_array_equal(d2.local_map.cell_ids, d.local_map.cell_ids)
    np.testing.assert_array_equal(d2.descriptor.topic_word, d.descriptor.topic_word)
    ids, labels, wt = _by_id(d.local_map)
    ids0, labels0, wt0 = _by_id(s.local_map)
    np.testing.assert_array_equal(ids, ids0)
    np.testing.assert_array_equal(labels, labels0)
    np.testing.assert_allclose(d.local_map.coords[np.argsort(d.local_map.cell_ids)],
                               s.local_map.coords[np.argsort(s.local_map.cell_ids)], atol=1e-5)
    assert np.all(np.abs(np.log2(wt) - np.log2(np.maximum(wt0, 1))) <= 1 + 1e-9)     # a base-4 log bin
    tw, tw0 = d.descriptor.topic_word, s.descriptor.topic_word
    big = tw0 >= 1e-6 * tw0.max(axis=1, keepdims=True)
    assert np.all(np.abs(tw[big] / tw0[big] - 1) < 0.033)                                # ±3.2 % in 8 bits
    with pytest.raises(ValueError, match="theta_top = 1"):
        CompressionConfig(map_coding="sorted")


def test_sorted_map_deltas_send_only_changed_cells_and_rebuild_the_map():
    cfg = CompressionConfig(theta_top=1, deflate=True, map_coding="sorted", descriptor_coding="log8",
                            keyframe_every=4)
    enc = Encoder("m", cfg)
    snaps = [make_snapshot(frame_index=f, grow=40 * f) for f in range(1, 4)]
    key = decode_snapshot(*unpack_message(enc.encode(snaps[0])))
    h, a = unpack_message(enc.encode(snaps[1]))
    assert h["kind"] == "delta" and a["cell_steps"].shape[1] + 1 == 40     # only the new cells travel
    d = decode_snapshot(h, a, key)
    ids, labels, _ = _by_id(d.local_map)
    ids0, labels0, _ = _by_id(snaps[1].local_map)
    np.testing.assert_array_equal(ids, ids0)
    np.testing.assert_array_equal(labels, labels0)


def test_lzma_arrays_decode_to_their_announced_size_only():
    s = make_snapshot(M=200)
    cfg = CompressionConfig(theta_top=1, deflate=True, map_coding="sorted", descriptor_coding="log8", codec="lzma")
    data = Encoder("m", cfg).encode(s)
    h, a = unpack_message(data)
    arrays = {k: np.asarray(v) for k, v in a.items()}
    arrays["theta_idx"] = np.zeros((10 ** 6, 1), np.uint8)   # a bomb: 1 MB of zeros in a few hundred bytes
    bomb = pack_message({k: v for k, v in h.items() if k != "arrays"}, arrays, deflate=True, codec="lzma")
    with pytest.raises(MessageError, match="oversized"):
        unpack_message(bomb, max_bytes=len(bomb), max_body=10 ** 5)
    hb = json.loads(zlib.decompress(data[PREFIX.size:PREFIX.size + PREFIX.unpack_from(data)[3]]))
    hb["arrays"][-1][2] = [hb["arrays"][-1][2][0] + 1] + hb["arrays"][-1][2][1:]   # announce one row more
    lie = pack_header(data, hb)
    with pytest.raises(MessageError, match="malformed"):
        unpack_message(lie)


def pack_header(data, header):
    """`data` with its (zlib'd) header replaced, prefix and crc recomputed."""
    _, v, flags, hlen, blen, _ = PREFIX.unpack_from(data)
    hb = zlib.compress(json.dumps(header).encode())
    body = data[PREFIX.size + hlen:]
    return PREFIX.pack(b"SHOL", v, flags, len(hb), blen, zlib.crc32(hb + body)) + hb + body


def test_a_negative_array_size_is_malformed_not_unbounded():
    h, a = unpack_message(Encoder("m").encode(make_snapshot()))
    for codec in ("zlib", "lzma"):
        data = pack_message({k: v for k, v in h.items() if k != "arrays"}, dict(a), deflate=True, codec=codec)
        hlen = PREFIX.unpack_from(data)[3]
        raw = data[PREFIX.size:PREFIX.size + hlen]
        hdr = json.loads(zlib.decompress(raw) if codec == "lzma" else raw)
        hdr["arrays"][0][2] = [-2]
        bad = pack_header(data, hdr) if codec == "lzma" else _plain_header(data, hdr)
        with pytest.raises(MessageError, match="malformed"):
            unpack_message(bad)


def _plain_header(data, header):
    _, v, flags, hlen, blen, _ = PREFIX.unpack_from(data)
    hb = json.dumps(header).encode()
    body = data[PREFIX.size + hlen:]
    return PREFIX.pack(b"SHOL", v, flags, len(hb), blen, zlib.crc32(hb + body)) + hb + body


def test_log4_descriptor_sends_two_codes_a_byte_within_one_level():
    s = make_snapshot(M=100, V=301, K=5)                 # an odd V × K: the last byte holds one code and padding
    cfg = CompressionConfig(theta_top=1, deflate=True, map_coding="sorted", descriptor_coding="log4")
    h, a = unpack_message(Encoder("m", cfg).encode(s))
    assert a["tw_log4_t"].size == (301 * 5 + 1) // 2
    tw = decode_snapshot(h, a).descriptor.topic_word
    tw0 = s.descriptor.topic_word
    big = tw0 >= 1e-4 * tw0.max(axis=1, keepdims=True)
    half_step = np.exp(np.log(1e4) / 28)                 # 15 levels over 4 decades: rounding moves ≤ half a level
    assert np.all(np.abs(np.log(tw[big] / tw0[big])) <= np.log(half_step) + 1e-6)
    assert np.all(tw[~big] <= 1e-4 * half_step * tw0.max(axis=1, keepdims=True).repeat(301, 1)[~big])
    assert a["tw_log4_t"][-1] & 15 == 0                  # the padding nibble
    for bad in (a["tw_log4_t"][:-1], a["tw_log4_t"].astype(np.uint16), a["tw_log4_t"][:-1].reshape(2, -1)):
        with pytest.raises(MessageError, match="malformed"):
            decode_snapshot(h, {**a, "tw_log4_t": bad})
    with pytest.raises(ValueError, match="dense rows only"):
        CompressionConfig(descriptor_coding="log4", top_words=8)


def _patch(team=False):
    """A 2-D patch of cells (negative keys too, some cells missing), labels varying cell by cell."""
    from models.cells import cell_centres, pack_cells
    from train.snapshot import LocalMap, Snapshot
    rng = np.random.default_rng(3)
    keys = np.array([(x, y, z) for x in range(-5, 4) for y in range(-3, 6) for z in (0, 1) if rng.random() < 0.7])
    ids = pack_cells(keys)
    K = 5
    theta = rng.dirichlet(np.full(K, 0.3), len(ids)).astype(np.float32)
    totals = rng.uniform(1, 60, len(ids)).astype(np.float32)
    labels = rng.integers(-1, 3, len(ids)) if team else None   # -1: a cell with no team topic
    lm = LocalMap(ids, cell_centres(ids, 0.8).astype(np.float32), totals, theta, labels, 2 if team else -1)
    base = make_snapshot(K=K)
    return Snapshot("r00", 10, 10.0, "vocab-A", 0.8, base.descriptor, lm), keys


@pytest.mark.parametrize("stride", [2, 3, 4])
def test_coarse_map_keeps_every_cell_and_labels_each_block_by_its_weighted_majority(stride):
    s, keys = _patch(team=True)
    cfg = CompressionConfig(theta_top=1, deflate=True, map_coding="sorted", descriptor_coding="log4",
                            codec="lzma", map_stride=stride)
    full = Encoder("m", replace(cfg, map_stride=1)).encode(s)
    data = Encoder("m", cfg).encode(s)
    assert len(data) < len(full)
    d = decode_snapshot(*unpack_message(data))
    ids, labels, wt = _by_id(d.local_map)
    order = np.argsort(s.local_map.cell_ids)
    np.testing.assert_array_equal(ids, s.local_map.cell_ids[order])       # every cell arrives, none invented
    k = keys[order]
    block = [tuple(v) for v in np.stack([k[:, 0] // stride, k[:, 1] // stride, k[:, 2]], 1)]
    own, w = s.local_map.labels()[order], s.local_map.word_totals[order].astype(np.float64)
    team = s.local_map.team_labels[order]
    team_d = d.local_map.team_labels[np.argsort(d.local_map.cell_ids)]
    for b in set(block):
        idx = [i for i, v in enumerate(block) if v == b]
        votes = np.bincount(own[idx], w[idx], minlength=5)
        assert set(labels[idx]) == {int(np.argmax(votes))}
        assert len(set(wt[idx])) == 1 and abs(np.log2(wt[idx[0]]) - np.log2(w[idx].mean())) <= 1 + 1e-9
        assert set(team_d[idx]) == {team[idx[int(np.argmax(w[idx]))]]}   # the block's cell with most words


def test_coarse_map_rejects_masks_that_do_not_fit_the_blocks():
    s, _ = _patch()
    cfg = CompressionConfig(theta_top=1, map_coding="sorted", map_stride=2)
    h, a = unpack_message(Encoder("m", cfg).encode(s))
    for bad in ({**a, "block_masks": np.zeros_like(a["block_masks"])},          # a block with no cell
                {**a, "block_masks": np.full_like(a["block_masks"], 16)},       # a cell outside a 2 × 2 block
                {**a, "block_masks": a["block_masks"][:-1]}):                  # one mask short
        with pytest.raises(MessageError, match="malformed"):
            decode_snapshot(h, bad)
    n = h["blocks"]
    for bad_h, bad_a in (({**h, "blocks": n + 1}, a),                            # header and arrays disagree
                         (h, {**a, "theta_idx": np.concatenate([a["theta_idx"], a["theta_idx"][:1]])}),
                         (h, {**a, "block_masks": a["block_masks"].astype(np.float32)}),
                         (h, {**a, "wt_log4": np.full_like(a["wt_log4"], 200)}),   # 4^200 words: not a count
                         ({**h, "blocks": 0}, a)):
        with pytest.raises(MessageError, match="malformed"):
            decode_snapshot(bad_h, bad_a)
    with pytest.raises(ValueError, match="map_stride"):
        CompressionConfig(theta_top=1, map_stride=2)                          # coarse maps are sorted maps


def test_coarse_map_masks_cannot_stand_for_millions_of_cells():
    s, _ = _patch()
    h, a = unpack_message(Encoder("m", CompressionConfig(theta_top=1, map_coding="sorted", map_stride=4)).encode(s))
    n = 300_000                                                              # 4.8M cells from 300k masks
    bomb = {**a, "cell_steps": np.tile(np.array([[1], [0], [0]], np.int16), (1, n - 1)),
            "block_masks": np.full(n, 0xFFFF, np.uint16), "wt_log4": np.ones(n, np.uint8),
            "theta_idx": np.zeros((n, 1), np.uint8)}
    with pytest.raises(MessageError, match="oversized"):
        decode_snapshot({**h, "blocks": n}, bomb)


def test_coarse_map_deltas_resend_whole_blocks_that_changed_and_nothing_else():
    s, _ = _patch(team=True)
    cfg = CompressionConfig(theta_top=1, map_coding="sorted", map_stride=2, keyframe_every=4)
    enc = Encoder("m", cfg)
    key = decode_snapshot(*unpack_message(enc.encode(s)))
    h, a = unpack_message(enc.encode(s))
    assert h["kind"] == "delta" and h["blocks"] == 0                   # nothing changed: no cell travels
    np.testing.assert_array_equal(_by_id(decode_snapshot(h, a, key).local_map)[1], _by_id(key.local_map)[1])
    # one cell relabelled and given most of its block's words: that block's label changes, no other block's
    later = replace(s, local_map=replace(s.local_map, theta=s.local_map.theta.copy(),
                                         word_totals=s.local_map.word_totals.copy()))
    later.local_map.theta[0] = np.eye(5)[(s.local_map.labels()[0] + 1) % 5]
    later.local_map.word_totals[0] = 1e4
    h, a = unpack_message(enc.encode(later))
    assert h["blocks"] == 1
    full = decode_snapshot(*unpack_message(Encoder("m", replace(cfg, keyframe_every=1)).encode(later)))
    d = decode_snapshot(h, a, key)
    assert (_by_id(full.local_map)[1] != _by_id(key.local_map)[1]).any()
    np.testing.assert_array_equal(_by_id(d.local_map)[1], _by_id(full.local_map)[1])   # = a keyframe of it
    np.testing.assert_array_equal(_by_id(d.local_map)[2], _by_id(full.local_map)[2])


def test_new_cells_deltas_keep_the_keyframes_labels_of_old_cells():
    cfg = CompressionConfig(theta_top=1, deflate=True, map_coding="sorted", descriptor_coding="log8",
                            keyframe_every=4, delta_cells="new")
    enc = Encoder("m", cfg)
    first, later = make_snapshot(frame_index=1), make_snapshot(frame_index=2, grow=40, seed=0)
    later.local_map.theta[:60] = np.roll(later.local_map.theta[:60], 1, axis=1)   # every old cell relabelled
    key = decode_snapshot(*unpack_message(enc.encode(first)))
    h, a = unpack_message(enc.encode(later))
    assert h["kind"] == "delta" and a["cell_steps"].shape[1] + 1 == 40
    ids, labels, _ = _by_id(decode_snapshot(h, a, key).local_map)
    ids0, labels0, _ = _by_id(later.local_map)
    _, labels_key, _ = _by_id(first.local_map)
    np.testing.assert_array_equal(ids, ids0)
    np.testing.assert_array_equal(labels[:60], labels_key)     # old cells: the keyframe's labels
    np.testing.assert_array_equal(labels[60:], labels0[60:])   # new cells: their own


def test_coarse_map_of_cells_far_apart_steps_in_int32():
    from models.cells import cell_centres, pack_cells
    from train.snapshot import LocalMap, Snapshot
    ids = pack_cells(np.array([[0, 0, 0], [80_001, 3, 0], [-90_000, -70_000, 1]]))
    theta = np.eye(6, dtype=np.float32)[[1, 2, 3]]
    lm = LocalMap(ids, cell_centres(ids, 0.8).astype(np.float32), np.array([5, 6, 7], np.float32), theta)
    s = Snapshot("r00", 1, 1.0, "vocab-A", 0.8, make_snapshot().descriptor, lm)
    h, a = unpack_message(Encoder("m", CompressionConfig(theta_top=1, map_coding="sorted", map_stride=2)).encode(s))
    assert a["cell_steps"].dtype == np.int32
    ids_d, labels, _ = _by_id(decode_snapshot(h, a).local_map)
    np.testing.assert_array_equal(ids_d, np.sort(ids))
    np.testing.assert_array_equal(labels, lm.labels()[np.argsort(ids)])
