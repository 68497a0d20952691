"""Choose shoal's fusion settings on a TRAINING world (never the evaluation worlds) and print the table.

    python eval/tools/tune_fusion.py --dataset datasets/train-env1 datasets/train-env2 [--trials 3]
    python eval/tools/tune_fusion.py --dataset datasets/train-env1-paper datasets/train-env2-paper --K 8 12 16 24 \
        --taus 0.75 0.8 0.85 --only-default-kind          # the K table: topics per robot, judged by the fused map
    python eval/tools/tune_fusion.py --dataset ... --taus 0.5 --only-default-kind --flowback \
        --interleave 0:0 0.3:0.02 0.35:0.02 0.4:0.02     # the interleave table, judged by the flow-back map
    python eval/tools/tune_fusion.py --dataset ... --taus 0.5 --only-default-kind --flowback \
        --team-weights 0 0.25 0.5                        # neighbour words in the re-inference under team topics
    python eval/tools/tune_fusion.py --dataset ... --taus 0.65 --only-default-kind --flowback \
        --team-smoothing 0 0.1 0.2 0.3                   # the Potts weight on the team labels over the cell grid
    python eval/tools/tune_fusion.py --dataset ... --taus 0.65 --only-default-kind --flowback --medoid
                                                     # flowback-auto: the label-free τ of the flow-back map
    python eval/tools/tune_fusion.py --dataset ... --taus 0.65 --only-default-kind --flowback --colour-translation
                                                     # each candidate with and without the colour translation

Each candidate is a clear-corr method (a fixed τ, or the label-free stable τ) with a FusionConfig (own-topic merge,
weighting); it is scored like the experiment (random subsets of robots, AMI against that world's ground truth).
The winner becomes the defaults, by hand, with this table on its docs/decisions/ page, so the evaluation data's labels never
choose anything.
"""
from __future__ import annotations

import argparse
import itertools
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from eval.groundtruth import ground_truth_for
from eval.methods import MEDOID, RECOMMENDED, FusionConfig, TeamInputs, flowback_over, get
from eval.metrics import score_map
from eval.protocol import robot_subset, score_method, single_scores
from eval.runcache import RunConfig, team_documents, train_dataset
from eval.tasks import add_scheduler_argument, log

_TAUS = (None, 0.3, 0.4, 0.5, 0.55, 0.6, 0.65, 0.7, 0.8)  # None = the label-free stable τ (clear-corr-auto)


def candidates(taus=_TAUS, only_default_kind: bool = False, interleaves=None) -> list[tuple[str, FusionConfig]]:
    """Every τ × own-topic merge × weighting × interleave (threshold, min share); `only_default_kind` keeps the
    default's merge and weighting, `interleaves` None the default's interleave."""
    d = FusionConfig()
    merges, weightings = ((d.merge_own,), (d.weighting,)) if only_default_kind else ((False, True), ("none", "lift"))
    interleaves = interleaves or [(d.interleave_threshold, d.interleave_min_share)]
    return [("clear-corr-auto" if t is None else f"clear-corr-{t:g}",
             FusionConfig(merge_own=m, weighting=w, interleave_threshold=it, interleave_min_share=ish))
            for t, m, w, (it, ish) in itertools.product(taus, merges, weightings, interleaves)]


def describe(c: tuple[str, FusionConfig], team_weight: float | None = None, smoothing: float | None = None) -> str:
    method, cfg = c
    return (f"{method:16s} merge_own={str(cfg.merge_own):5s} weighting={cfg.weighting} "
            f"interleave={cfg.interleave_threshold:g}:{cfg.interleave_min_share:g}"
            + ("" if cfg.colour_translation else " colour_translation=off")
            + ("" if team_weight is None else f" team_weight={team_weight:g}")
            + ("" if smoothing is None else f" smoothing={smoothing:g}"))


def _interleave_pair(text: str) -> tuple[float, float]:
    try:
        t, s = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--interleave wants THRESHOLD:MIN_SHARE, got {text!r}") from None
    return t, s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", nargs="+", type=Path, required=True)
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--robots", nargs="+", type=int, default=[3, 6, 12])
    ap.add_argument("--runs", type=Path, default=Path("runs"))
    add_scheduler_argument(ap)
    ap.add_argument("--single", action="store_true", help="also train the single robot, for reference")
    ap.add_argument("--K", type=int, nargs="+", default=[RunConfig().robot.model.num_topics],
                    help="topics per robot: each K trains its own robots, and its candidates are scored apart")
    ap.add_argument("--taus", type=float, nargs="+", default=None,
                    help="fixed τ values (default: 0.3 … 0.8); the stable τ (auto) is always a candidate")
    ap.add_argument("--only-default-kind", action="store_true", help="keep the default merge and weighting")
    ap.add_argument("--interleave", type=_interleave_pair, nargs="+", default=None,
                    help="interleave merge settings THRESHOLD:MIN_SHARE to cross with the τ candidates (0:0 = off)")
    ap.add_argument("--flowback", action="store_true",
                    help="score each candidate's flow-back map (team topics re-infer the cells) instead of its fusion")
    ap.add_argument("--team-weights", type=float, nargs="+", default=None,
                    help="with --flowback: neighbour weights of the documents the team topics re-infer, crossed with "
                         "the candidates (default: the model's team_neighbour_weight)")
    ap.add_argument("--medoid", action="store_true",
                    help=f"with --flowback: also score {MEDOID} (the medoid of the flow-back maps over its τ grid)")
    ap.add_argument("--team-smoothing", type=float, nargs="+", default=None,
                    help="with --flowback: Potts weights on the team labels over each robot's cell grid, crossed "
                         "with the candidates (default: the model's team_label_smoothing)")
    ap.add_argument("--colour-translation", action="store_true",
                    help="with --flowback: each candidate also with FusionConfig.colour_translation the other way "
                         "(the robots' colour words translated into the team's; docs/decisions/colour-translation.md)")
    a = ap.parse_args(argv)
    per_k = candidates((None, *a.taus) if a.taus else _TAUS, a.only_default_kind, a.interleave)
    if (a.team_weights or a.team_smoothing or a.medoid or a.colour_translation) and not a.flowback:
        ap.error("--team-weights, --team-smoothing, --medoid and --colour-translation need --flowback")
    if a.colour_translation:
        per_k += [(m, replace(c, colour_translation=not c.colour_translation)) for m, c in per_k]
    if a.medoid:
        per_k.append((MEDOID, FusionConfig()))
    cands = [(K, c, w, b) for K in a.K for c in per_k for w in (a.team_weights or [None])
             for b in (a.team_smoothing or [None])]
    scores = np.zeros((len(cands), len(a.dataset), len(a.robots)))
    for d, ds in enumerate(a.dataset):
        for K in a.K:
            _score_dataset(ds, K, a, [(i, c, w, b) for i, (k, c, w, b) in enumerate(cands) if k == K], scores[:, d])
    mean = scores.mean(axis=(1, 2))
    print("| candidate | " + " | ".join(f"{ds.name} n={n}" for ds in a.dataset for n in a.robots) + " | mean |")
    print("|---|" + "---|" * (len(a.dataset) * len(a.robots) + 1))
    for c in np.argsort(-mean):
        cells = " | ".join(f"{v:.3f}" for v in scores[c].ravel())
        print(f"| K={cands[c][0]:<3d} {describe(*cands[c][1:])} | {cells} | {mean[c]:.3f} |")
    K, best, w, b = cands[int(np.argmax(mean))]
    model = RunConfig().robot.model
    print(f"best: K={K} {describe(best, w, b)}  (default now: K={model.num_topics} "
          f"{describe((RECOMMENDED, FusionConfig()), model.team_neighbour_weight, model.team_label_smoothing)})")
    return 0


def _score_dataset(ds: Path, K: int, a, cands: list[tuple[int, tuple[str, FusionConfig], float | None, float | None]],
                  scores: np.ndarray) -> None:
    """Adds each (index, candidate, team weight, smoothing)'s mean AMI per robot count into scores[index, robot
    count], for robots with K topics; logs the paper's references at all robots (and the single robot with
    --single)."""
    cfg = RunConfig(run_root=a.runs, scheduler=a.scheduler).with_topics(K)
    runs = train_dataset(ds, cfg, progress=log, with_single=a.single)
    gt = ground_truth_for(ds, runs, cfg, progress=log)
    streams = sorted(runs.final)
    weights = {w for _, _, w, _ in cands}
    docs = {w: {s: team_documents(runs.root / s, runs.final[s], cfg, w) for s in streams} for w in weights} \
        if a.flowback else None
    for r, n in enumerate(a.robots):
        n = min(n, len(streams))
        for t in range(a.trials):
            chosen = robot_subset(streams, n, t, seed=12345)
            for i, (method, c), w, b in cands:
                team = TeamInputs(runs.final) if docs is None else TeamInputs(
                    runs.final, docs[w], smoothing=cfg.robot.model.team_label_smoothing if b is None else b)
                strategy = get(method) if docs is None else flowback_over(method)
                fused = strategy.map(team, chosen, c)
                scores[i, r] += score_map(fused.cell_ids, fused.labels, gt).ami / a.trials
    for m in ("clear-cos-0.75", "hungarian-l2"):
        log(f"{ds.name} K={K}: {m} at {len(streams)} robots: "
            f"{score_method(TeamInputs(runs.final), streams, m, gt, FusionConfig()):.3f}")
    if runs.single is not None:
        log(f"{ds.name} K={K}: single robot: "
            + ", ".join(f"{k} {v:.3f}" for k, v in
                        single_scores(TeamInputs(runs.final, smoothing=cfg.robot.model.team_label_smoothing,
                                                 single=runs.single), gt).items()))


if __name__ == "__main__":
    sys.exit(main())
