"""Team topics that flow back: pooling, re-inference, the downlink message, and the fleet's use of team labels."""
from dataclasses import replace

import numpy as np
import pytest

from eval.fusion import (fuse_with_reported_team_labels, fuse_with_team_topics, fuse_with_team_topics_medoid,
                         medoid_index, team_topics)
from eval.metrics import CellGroundTruth, score_map
from train.fleet.framing import MessageError, pack_message
from train.snapshot import LocalMap, Snapshot, TopicDescriptor
from train.fleet.downlink import (TEAM_SCHEMA, TRANSLATED_SCHEMA, as_received, decode_team, encode_team,
                                  team_codes)
from train.fleet.limits import FleetLimits
from train.teamtopics import TeamTopics, pooled_team_topics, reinfer_with_team, smoothed_labels

V, CLASSES = 40, 3
PHI = np.random.default_rng(0).dirichlet(np.full(V, 0.1), size=CLASSES)


def robot(name, classes, perm, rng, words=400):
    """A robot whose topic perm[c] describes class c, with each cell's words drawn from its class."""
    counts = np.stack([rng.multinomial(words, PHI[c]) for c in classes]).astype(np.float64)
    K = CLASSES
    theta = np.full((len(classes), K), 0.01)
    theta[np.arange(len(classes)), perm[classes]] = 1.0
    tw = np.zeros((K, V))
    for c in range(CLASSES):
        tw[perm[c]] = counts[classes == c].sum(0)
    ids = np.arange(len(classes), dtype=np.int64) + 1000 * int(name[1:])
    snap = Snapshot(name, 10, 1.0, "v", 0.8, TopicDescriptor(tw.astype(np.float32), tw.sum(1).astype(np.float32)),
                    LocalMap(ids, np.zeros((len(ids), 3)), counts.sum(1).astype(np.float32), theta.astype(np.float32)))
    return snap, counts


def team(n=4, cells=90, seed=1):
    rng = np.random.default_rng(seed)
    out = [robot(f"r{i}", np.arange(cells) % CLASSES, rng.permutation(CLASSES), rng) for i in range(n)]
    gt = CellGroundTruth(np.sort(np.concatenate([s.local_map.cell_ids for s, _ in out])), None)
    gt = CellGroundTruth(gt.cell_ids, (gt.cell_ids % 1000) % CLASSES)
    return [s for s, _ in out], [c for _, c in out], gt


def test_pooled_team_topics_are_distributions_of_the_matched_topics():
    tw = [np.array([[1.0, 0, 3], [0, 2, 0]]), np.array([[0, 4.0, 0], [2, 0, 6]])]
    t = pooled_team_topics(tw, [np.array([0, 1]), np.array([1, 0])], "v", round_=7)
    assert t.round == 7 and t.num_topics == 2
    assert np.allclose(t.topic_word.sum(1), 1.0)
    assert np.allclose(t.topic_word[0], [0.25, 0, 0.75], atol=1e-4) and np.allclose(t.topic_word[1], [0, 1, 0], atol=1e-4)
    with pytest.raises(ValueError, match="no matched"):
        pooled_team_topics(tw, [np.array([-1, -1]), np.array([-1, -1])], "v")


def test_reinference_labels_cells_by_the_team_topic_of_their_class():
    rng = np.random.default_rng(3)
    cls = np.arange(60) % CLASSES
    docs = np.stack([rng.multinomial(30, PHI[c]) for c in cls]).astype(np.float64)
    theta = reinfer_with_team(docs, TeamTopics(0, "v", PHI[[2, 0, 1]].astype(np.float32)))
    assert np.allclose(theta.sum(1), 1.0, atol=1e-5)
    assert (theta.argmax(1) == np.array([1, 2, 0])[cls]).all()


def line_neighbours(n):
    """Rows of a 1-D chain of n cells: left and right (-1 at the ends)."""
    i = np.arange(n)
    return np.stack([np.where(i > 0, i - 1, -1), np.where(i < n - 1, i + 1, -1)], axis=1)


def test_potts_step_folds_a_close_speckle_into_its_terrain_and_keeps_clear_evidence():
    theta = np.tile([0.9, 0.1], (9, 1)).astype(np.float32)
    theta[4] = [0.45, 0.55]            # a close call inside terrain 0: its neighbours decide
    theta[7] = [0.001, 0.999]          # clear evidence for topic 1: kept
    nb = line_neighbours(9)
    assert np.array_equal(smoothed_labels(theta, nb, 0.0), theta.argmax(1))   # weight 0: θ's argmax
    got = smoothed_labels(theta, nb, 0.2)
    assert got[4] == 0 and got[7] == 1 and (np.delete(got, 7) == 0).all()
    perm = np.random.default_rng(0).permutation(9)   # every cell at once: the order of the cells does not matter
    inv = np.argsort(perm)
    nb_p = np.where(nb[perm] >= 0, inv[np.maximum(nb[perm], 0)], -1)
    assert np.array_equal(smoothed_labels(theta[perm], nb_p, 0.2), got[perm])
    assert smoothed_labels(np.zeros((0, 2), np.float32), np.zeros((0, 2), np.int64), 0.2).shape == (0,)


def test_flowback_fusion_names_every_robot_s_cells_by_team_topics():
    snaps, counts, gt = team()
    fused, t = fuse_with_team_topics(snaps, counts)
    assert t.num_topics == CLASSES and fused.method == "flowback"
    assert score_map(fused.cell_ids, fused.labels, gt).ami == pytest.approx(1.0)
    with pytest.raises(ValueError, match="documents"):
        fuse_with_team_topics(snaps, [c[:5] for c in counts])


def test_medoid_picks_the_labeling_the_others_agree_with():
    base = np.repeat(np.arange(4), 25)
    split = np.where(base == 3, 3 + np.arange(100) % 2, base)   # one class split cell by cell
    merged = np.where(base == 3, 2, base)                        # two classes as one
    renamed = (base + 1) % 4                                     # base's partition under other ids
    assert medoid_index([split, merged, base, renamed]) == 2     # base and renamed tie: the first
    assert medoid_index([base]) == 0
    with pytest.raises(ValueError, match="same items"):
        medoid_index([base, base[:5]])


def test_flowback_auto_keeps_the_grid_map_it_chose_in_the_fusion_and_the_protocol():
    from eval.methods import PROTOCOL_METHODS, FusionConfig, get
    from eval.methods import TeamInputs
    from eval.protocol import fused_map
    snaps, counts, gt = team()
    fused, _, tau = fuse_with_team_topics_medoid(snaps, counts, taus=(0.3, 0.65, 0.95))
    assert tau in (0.3, 0.65, 0.95)
    assert np.array_equal(fused.labels, fuse_with_team_topics(snaps, counts, f"clear-corr-{tau:g}")[0].labels)
    assert score_map(fused.cell_ids, fused.labels, gt).ami == pytest.approx(1.0)
    inputs = TeamInputs({s.robot: s for s in snaps}, {s.robot: c for s, c in zip(snaps, counts)})
    via = fused_map(inputs, [s.robot for s in snaps], "flowback-auto", FusionConfig())
    assert np.array_equal(via.labels, fuse_with_team_topics_medoid(snaps, counts)[0].labels)
    assert get("flowback-auto").opt_in and "flowback-auto" not in PROTOCOL_METHODS   # its cost: asked for by name


def test_team_message_round_trip_and_rejections():
    t = TeamTopics(12, "vh", PHI.astype(np.float32))
    data = encode_team(t, "m")
    back = decode_team(data, "m")
    assert back.round == 12 and back.vocab_hash == "vh"
    assert np.array_equal(back.topic_word, as_received(t).topic_word)   # the experiment re-infers with the same
    assert np.allclose(back.topic_word.sum(1), 1.0, atol=1e-5)
    big = t.topic_word > 1e-3 * t.topic_word.max(axis=1, keepdims=True)
    assert (np.abs(back.topic_word / t.topic_word - 1)[big] < 0.04).all()   # log8: ±3.2 % (+ renormalising)
    with pytest.raises(MessageError) as e:
        decode_team(data, "other")
    assert e.value.reason == "wrong_mission"
    bad = bytearray(data)
    bad[-1] ^= 0xFF
    with pytest.raises(MessageError) as e:
        decode_team(bytes(bad), "m")
    assert e.value.reason == "checksum"
    header = {"schema": TEAM_SCHEMA, "mission": "m", "round": 1, "vocab_hash": "vh"}
    codes = team_codes(t)
    for arrays in ({"topic_word": PHI.astype(np.float32)},                                  # the float layout of /1
                   {**codes, "tw_scale": np.full(CLASSES, np.nan, np.float32)},
                   {**codes, "tw_scale": -codes["tw_scale"]},
                   {**codes, "tw_log8_t": np.zeros_like(codes["tw_log8_t"])},              # empty topics
                   {**codes, "tw_log8_t": codes["tw_log8_t"].astype(np.float32)}):
        with pytest.raises(MessageError) as e:
            decode_team(pack_message(header, arrays), "m")
        assert e.value.reason == "malformed"
    old = pack_message({**header, "schema": "shoal-team/1"}, {"topic_word": PHI.astype(np.float32)})
    with pytest.raises(MessageError) as e:
        decode_team(old, "m")
    assert e.value.reason == "wrong_schema"


def translated_team(robots=("r0", "r1"), bins=(4, 3), seed=3):
    rng = np.random.default_rng(seed)
    channels = {r: tuple(0.8 * np.eye(b) + 0.2 * rng.dirichlet(np.ones(b), size=b) for b in bins) for r in robots}
    return TeamTopics(7, "vh", PHI.astype(np.float32), bins, channels)


def test_translated_team_message_round_trip():
    t = translated_team()
    data = encode_team(t, "m")
    back = decode_team(data, "m", vocab_size=V)
    assert back.colour_bins == (4, 3) and sorted(back.translations) == ["r0", "r1"]
    for r, ts in t.translations.items():
        for T, got in zip(ts, back.translations[r]):
            assert np.allclose(got.sum(1), 1.0) and np.abs(got / T - 1).max() < 0.07   # log8, rows renormalised
    received = as_received(t)   # the experiment re-infers with what the robots decode
    assert all(np.array_equal(a, b) for r in t.translations for a, b in zip(received.translations[r],
                                                                            back.translations[r]))
    docs = np.random.default_rng(0).poisson(2.0, (5, V)).astype(np.float64)
    moved = back.documents_for("r0", docs)
    assert np.array_equal(moved[:, :V - 7], docs[:, :V - 7]) and not np.allclose(moved, docs)
    assert np.allclose(moved.sum(1), docs.sum(1))
    assert back.documents_for("r9", docs) is docs   # a robot the round does not name keeps its words
    plain = decode_team(encode_team(TeamTopics(7, "vh", PHI.astype(np.float32)), "m"), "m")
    assert plain.translations == {} and plain.colour_bins == ()


def test_translated_team_messages_that_overstate_or_contradict_are_refused():
    t = translated_team()
    header = {"schema": TRANSLATED_SCHEMA, "mission": "m", "round": 7, "vocab_hash": "vh", "colour_bins": [4, 3],
              "translated": ["r0", "r1"]}
    codes = team_codes(t)
    cases = [
        ({**header, "schema": TEAM_SCHEMA}, codes, "malformed"),                  # /2 carries no translations
        ({k: v for k, v in header.items() if k != "translated"}, codes, "malformed"),
        (header, {k: v for k, v in codes.items() if k != "ct_log8"}, "malformed"),
        ({**header, "translated": ["r0", "r0"]}, codes, "malformed"),
        ({**header, "colour_bins": [30, 20]}, codes, "malformed"),               # more colour words than V
        ({**header, "colour_bins": [0, 7]}, codes, "malformed"),
        ({**header, "colour_bins": [1] * 9}, codes, "oversized"),
        ({**header, "colour_bins": [65]}, codes, "oversized"),                   # a channel of 65² words
        ({**header, "colour_bins": [2, 5]}, codes, "malformed"),                 # codes of other shapes
        ({**header, "colour_bins": "4,3"}, codes, "bad_header"),
        ({**header, "translated": [0, 1]}, codes, "bad_header"),
        (header, {**codes, "ct_log8": codes["ct_log8"].astype(np.float32)}, "malformed"),
        (header, {**codes, "ct_log8": np.zeros_like(codes["ct_log8"])}, "malformed"),   # all-zero channel rows
    ]
    for h, arrays, reason in cases:
        with pytest.raises(MessageError) as e:
            decode_team(pack_message(h, arrays), "m")
        assert e.value.reason == reason, (h, reason)
    with pytest.raises(MessageError) as e:
        decode_team(encode_team(t, "m"), "m", FleetLimits(max_team_robots=1))
    assert e.value.reason == "oversized"


def test_a_robot_decodes_only_its_own_colour_channels():
    many = translated_team(robots=[f"r{i}" for i in range(4096)], bins=(13, 8))
    data = encode_team(replace(many, topic_word=np.full((2, 30), 1 / 30, np.float32)), "m")
    own = decode_team(data, "m", robot="r17")
    assert list(own.translations) == ["r17"]
    assert np.abs(own.translations["r17"][0] - many.translations["r17"][0]).max() < 0.05
    assert decode_team(data, "m", robot="not-named").translations == {}


def test_team_message_is_a_quarter_of_float32_and_fits_an_acoustic_bucket():
    rng = np.random.default_rng(5)
    t = TeamTopics(1, "vh", rng.dirichlet(np.full(277, 0.3), size=16).astype(np.float32))
    size = len(encode_team(t, "mission"))
    assert size < 0.3 * t.topic_word.nbytes and size < 8000


def test_node_translates_team_labels_of_an_earlier_round():
    snaps, counts, gt = team()
    t0 = team_topics(snaps)
    # robot r0 reports team labels of round 5 (those topics, in another order); the others only own topics
    perm = np.array([2, 0, 1])
    old = TeamTopics(5, "v", t0.topic_word[perm])
    inv = np.argsort(perm)
    labels = inv[t0_labels(snaps[0], t0)]   # the same labelling, in round 5's ids
    lm = snaps[0].local_map
    snaps[0] = Snapshot(snaps[0].robot, 11, 1.0, "v", 0.8, snaps[0].descriptor,
                        LocalMap(lm.cell_ids, lm.coords, lm.word_totals, lm.theta, labels, 5))
    fused, new = fuse_with_reported_team_labels(snaps, {5: old}, round_=6)
    assert new.round == 6
    assert score_map(fused.cell_ids, fused.labels, gt).ami == pytest.approx(1.0)
    # a round the node no longer knows: the robot's own topics label its cells
    fused, _ = fuse_with_reported_team_labels(snaps, {}, round_=7)
    assert score_map(fused.cell_ids, fused.labels, gt).ami == pytest.approx(1.0)


def t0_labels(snap, t0):
    """Each cell's team topic id in t0 (via its class's descriptor)."""
    return reinfer_with_team(snap.descriptor.topic_word[snap.local_map.labels()], t0).argmax(1)


class _Stub:
    """A transport session stand-in: publishers and subscribers that record what they are given."""

    def __init__(self):
        self.put, self.subs = [], {}

    def declare_publisher(self, key):
        return type("P", (), {"put": lambda _, data: self.put.append(data), "undeclare": lambda _: None})()

    def declare_subscriber(self, key, cb):
        self.subs[key] = cb
        return type("S", (), {"undeclare": lambda _: None})()


def test_robot_keeps_the_newest_valid_team_topics_and_counts_the_downlink():
    from train.fleet.auth import AuthConfig
    from train.fleet.config import FleetConfig
    from train.fleet.publisher import FleetPublisher
    from train.fleet.transport import team_key
    stub = _Stub()
    unsigned = AuthConfig(mode="none")
    pub = FleetPublisher(FleetConfig(mission="m", auth=unsigned), "r01", session=stub)
    assert team_key("m") in stub.subs and pub.latest_team() is None
    t5, t4 = TeamTopics(5, "v", PHI.astype(np.float32)), TeamTopics(4, "v", PHI.astype(np.float32))
    assert pub.receive_team(encode_team(t5, "m"))
    assert not pub.receive_team(encode_team(t4, "m"))          # older round
    assert not pub.receive_team(encode_team(t5, "other"))      # another mission
    assert not pub.receive_team(b"garbage")
    assert pub.latest_team().round == 5
    d = pub.report()["downlink"]
    assert d["received"] == 1 and d["stale"] == 1 and d["rejected"] == 2 and d["bytes"] > 0
    off = FleetPublisher(FleetConfig(mission="m", team_topics=False, auth=unsigned), "r02", session=_Stub())
    assert off.sub is None
    t6 = replace(translated_team(robots=("r00", "r01", "r02")), round=6)
    assert pub.receive_team(encode_team(t6, "m"))              # /3: the robot keeps its own channels only
    assert list(pub.latest_team().translations) == ["r01"] and pub.latest_team().colour_bins == (4, 3)
