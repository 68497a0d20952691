"""Single-robot map quality: the neural topic model vs scikit-learn LDA (partial_fit) on the same words, the
same cells, the same K and the same replay schedule, on both simulated environments. Prints a table.

    python eval/bench/bench_topics.py [--seed 0] [--preset small] [--K 8] [--V 256] [--envs 1 2]

--seed picks the evaluation world; tuning (K, V, ...) must use a training seed (e.g. 1001), never this one.
"""
from __future__ import annotations

import argparse
import hashlib
import pickle
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from eval.metrics import cell_ground_truth, score_map
from models.backbone import FEATURES_VERSION
from models.cell_counts import CellConfig, CellMap
from models.vocabulary import VocabConfig
from models.words import WordExtractor, WordsConfig
from train.config import RobotConfig, TrainConfig
from train.module import sample_replay
from train.online import train_on_payloads
from train.stream import RobotStream
from train.vocab import training_vocabulary


def _single_robot_frames(env: int, preset: str, seed: int):
    from data.simulate import simulate_streams
    from data.world import WorldConfig
    return simulate_streams(WorldConfig(env=env, preset=preset, seed=seed), single_robot=True)["r00"]


def _stream_payloads(env: int, preset: str, seed: int, vocab, cells: CellConfig, cache: Path):
    """Per-frame cell counts and the per-cell ground truth of one stream (cached: rendering dominates)."""
    key = hashlib.sha256(f"{env}-{preset}-{seed}-{vocab.hash}-{FEATURES_VERSION}-{cells}-FramePayload".encode()
                         ).hexdigest()[:16]
    path = cache / f"payloads-{key}.pkl"
    if path.is_file():
        return pickle.loads(path.read_bytes())
    frames = _single_robot_frames(env, preset, seed)
    payloads = list(RobotStream(frames, WordExtractor(vocab, WordsConfig()), cells))
    gt = cell_ground_truth(frames, cells.cell_size)   # labels are used for scoring only
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps((payloads, gt)))
    return payloads, gt


def _run_neural(payloads, cfg: RobotConfig, vocab):
    t0 = time.perf_counter()
    module = train_on_payloads(payloads, cfg, vocab.size, vocab.hash)
    snap = module.make_snapshot()
    return snap.local_map.cell_ids, snap.local_map.labels(), time.perf_counter() - t0, snap.extra


def _run_lda(payloads, K: int, V: int, tcfg: TrainConfig, cell_size: float):
    """sklearn online LDA fed exactly the replay batches the neural model sees (same rng, same schedule)."""
    from sklearn.decomposition import LatentDirichletAllocation
    t0 = time.perf_counter()
    n_cells = len({int(i) for p in payloads if p.counts is not None for i in p.counts.cell_ids})
    lda = LatentDirichletAllocation(n_components=K, total_samples=n_cells, random_state=tcfg.seed)
    cmap, rng, seen = CellMap(V, cell_size), np.random.default_rng(tcfg.seed), 0
    for p in payloads:
        seen += 1
        if p.counts is None:
            continue
        rows = cmap.add(p.counts)
        if len(cmap) < tcfg.min_cells:
            continue
        for _ in range(tcfg.steps_per_frame):
            lda.partial_fit(cmap.dense(sample_replay(rng, rows, len(cmap), tcfg)))
    theta = lda.transform(cmap.csr())
    return cmap.ids, theta.argmax(axis=1), time.perf_counter() - t0


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--envs", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--K", type=int, nargs="+", default=[RobotConfig().model.num_topics])
    ap.add_argument("--V", type=int, default=VocabConfig().num_visual_words, help="visual words (k-means size)")
    ap.add_argument("--alpha", type=float, default=None)
    ap.add_argument("--no-lda", action="store_true")
    ap.add_argument("--cache", default="cache/bench")
    a = ap.parse_args(argv)
    vocab = training_vocabulary(replace(VocabConfig(), num_visual_words=a.V))
    base = RobotConfig()
    if a.alpha is not None:
        base = replace(base, model=replace(base.model, alpha=a.alpha))
    print(f"world seed {a.seed}, preset {a.preset}, vocabulary {vocab.hash} (V={vocab.size}, {a.V} visual)")
    print("| env | K | cells | neural AMI | topics used | neural s | LDA AMI | LDA s |")
    print("|---|---|---|---|---|---|---|---|")
    for env in a.envs:
        payloads, gt = _stream_payloads(env, a.preset, a.seed, vocab, base.cells, Path(a.cache))
        for K in a.K:
            cfg = replace(base, model=replace(base.model, num_topics=K))
            ids, lab, secs, extra = _run_neural(payloads, cfg, vocab)
            s_n = score_map(ids, lab, gt)
            if a.no_lda:
                lda_cols = "– | –"
            else:
                ids_l, lab_l, secs_l = _run_lda(payloads, K, vocab.size, cfg.train, cfg.cells.cell_size)
                lda_cols = f"{score_map(ids_l, lab_l, gt).ami:.3f} | {secs_l:.0f}"
            print(f"| {env} | {K} | {s_n.n_cells} | {s_n.ami:.3f} | {extra['topics_used']} | {secs:.0f} | {lda_cols} |",
                  flush=True)


if __name__ == "__main__":
    main()
