"""Bandwidth study: bytes per exchange vs fused-map AMI over a sweep of message compression settings.

    python eval/bench/bench_bandwidth.py --run RUN [--gt GT.npz | --dataset DIR] [--out reports/bandwidth]

RUN holds one folder per robot with snapshots/*.npz (the series a robot would send) and final_snapshot.npz.
Each setting encodes every robot's series through the real wire format (keyframes + deltas where configured),
decodes it as the fusion node does, fuses the robots' last decoded snapshots with CLEAR and scores the map:
against ground truth when given, else against the uncompressed fused map. It prints one row per setting, the
smallest setting within 2% of the uncompressed AMI (also requiring the map to agree with the uncompressed one,
AMI-to-uncompressed ≥ 0.98), and writes a curve PNG + JSON under --out.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from eval.fusion import fuse_snapshots
from eval.methods import RECOMMENDED
from eval.metrics import load_ground_truth
from train.fleet.auth import TAG_BYTES, sign, verify
from train.fleet.compression import CompressionConfig
from train.fleet.messages import Encoder, decode_snapshot
from train.fleet.framing import unpack_message
from train.snapshot import Snapshot

_BENCH_KEY = bytes(range(32))   # any key: only the tag's size matters here

C = CompressionConfig
SMALL = dict(dtype="float16", compact_ids=True, send_coords=False, deflate=True)
SORTED = dict(theta_top=1, send_extra=False, deflate=True)   # the map as sorted steps, labels and log2 totals
_SETTINGS: dict[str, CompressionConfig] = {
    "float32 (uncompressed)": C(),
    "float16": C(dtype="float16"),
    "float16+deflate": C(dtype="float16", deflate=True),
    "f16, θ top3 q8, ids16": C(theta_top=3, theta_bits=8, **SMALL),
    "f16, θ argmax, ids16": C(theta_top=1, **SMALL),
    "f16, θ argmax, ids16, delta/5": C(theta_top=1, keyframe_every=5, **SMALL),
    "top128 words, θ top3 q8": C(top_words=128, theta_top=3, theta_bits=8, **SMALL),
    "top64 words, θ top3 q8": C(top_words=64, theta_top=3, theta_bits=8, **SMALL),
    "top32 words, θ top3 q8": C(top_words=32, theta_top=3, theta_bits=8, **SMALL),
    "top16 words, θ top3 q8": C(top_words=16, theta_top=3, theta_bits=8, **SMALL),
    "top8 words, θ top3 q8": C(top_words=8, theta_top=3, theta_bits=8, **SMALL),
    "mass 0.9, θ top3 q8": C(word_mass=0.9, theta_top=3, theta_bits=8, **SMALL),
    "mass 0.75, θ top3 q8": C(word_mass=0.75, theta_top=3, theta_bits=8, **SMALL),
    "mass 0.5, θ top3 q8": C(word_mass=0.5, theta_top=3, theta_bits=8, **SMALL),
    "top32 words, θ argmax": C(top_words=32, theta_top=1, **SMALL),
    "top16 words, θ argmax": C(top_words=16, theta_top=1, **SMALL),
    "top4 words, θ argmax": C(top_words=4, theta_top=1, **SMALL),
    "top2 words, θ argmax": C(top_words=2, theta_top=1, **SMALL),
    "top1 word, θ argmax": C(top_words=1, theta_top=1, **SMALL),
    "top32, θ top3 q8, delta/5": C(top_words=32, theta_top=3, theta_bits=8, keyframe_every=5, **SMALL),
    "top16, θ argmax, delta/5": C(top_words=16, theta_top=1, keyframe_every=5, **SMALL),
    "top32, θ top3 q8, delta/5 tol.1": C(top_words=32, theta_top=3, theta_bits=8, keyframe_every=5, delta_tol=0.1,
                                         **SMALL),
    "top16, θ argmax, delta/5 tol.25": C(top_words=16, theta_top=1, keyframe_every=5, delta_tol=0.25, **SMALL),
    "sorted map, f16": C(map_coding="sorted", theta_top=1, send_extra=False, **SMALL),
    "sorted map, log8": C(map_coding="sorted", descriptor_coding="log8", **SORTED),
    "sorted map, log8, delta/5": C(map_coding="sorted", descriptor_coding="log8", keyframe_every=5, **SORTED),
    "sorted map, log8, lzma": C(map_coding="sorted", descriptor_coding="log8", codec="lzma", **SORTED),
    "sorted map, log8, lzma, delta/5": C(map_coding="sorted", descriptor_coding="log8", codec="lzma",
                                         keyframe_every=5, **SORTED),
    "sorted, log8, top64, delta/5": C(top_words=64, map_coding="sorted", descriptor_coding="log8", codec="lzma",
                                      keyframe_every=5, **SORTED),
    "sorted, log8, top16, delta/5": C(top_words=16, map_coding="sorted", descriptor_coding="log8", codec="lzma",
                                      keyframe_every=5, **SORTED),
    "sorted, log8, top4, delta/5": C(top_words=4, map_coding="sorted", descriptor_coding="log8", codec="lzma",
                                     keyframe_every=5, **SORTED),
    "sorted, log8, top1, delta/5": C(top_words=1, map_coding="sorted", descriptor_coding="log8", codec="lzma",
                                     keyframe_every=5, **SORTED),
    # below 5 kB: the descriptor in 4-bit codes, deltas that carry only the cells the keyframe lacks (the receiver
    # keeps the keyframe's labels for the rest)
    "sorted, log4, delta/5": C(map_coding="sorted", descriptor_coding="log4", codec="lzma", keyframe_every=5,
                               **SORTED),
    "sorted, log8, delta/5 new cells": C(map_coding="sorted", descriptor_coding="log8", codec="lzma",
                                         keyframe_every=5, delta_cells="new", **SORTED),
    "sorted, log4, delta/5 new cells": C(map_coding="sorted", descriptor_coding="log4", codec="lzma",
                                         keyframe_every=5, delta_cells="new", **SORTED),
    # coarser maps: one label per 2 × 2 / 4 × 4 column block (every cell still arrives, via the block's mask)
    "sorted/2, log4, delta/5": C(map_coding="sorted", map_stride=2, descriptor_coding="log4", codec="lzma",
                                 keyframe_every=5, **SORTED),
    "sorted/4, log4, delta/5": C(map_coding="sorted", map_stride=4, descriptor_coding="log4", codec="lzma",
                                 keyframe_every=5, **SORTED),
    "sorted/4, log4, delta/5 new cells": C(map_coding="sorted", map_stride=4, descriptor_coding="log4",
                                           codec="lzma", keyframe_every=5, delta_cells="new", **SORTED),
    # descriptor rows only in keyframes (delta_tol 2: an L1 change never exceeds it), keyframe every 2nd message
    "sorted/4, log4, desc. in keyframes/2, new cells": C(map_coding="sorted", map_stride=4,
                                                         descriptor_coding="log4", codec="lzma", keyframe_every=2,
                                                         delta_cells="new", delta_tol=2.0, **SORTED),
    "sorted/4, log4, desc. in keyframes/5, new cells": C(map_coding="sorted", map_stride=4,
                                                         descriptor_coding="log4", codec="lzma", keyframe_every=5,
                                                         delta_cells="new", delta_tol=2.0, **SORTED),
}


def load_series(run: Path, pattern: str = "r[0-9]*") -> dict[str, list[Snapshot]]:
    """Per robot folder (matching `pattern`): its snapshots in frame order (final_snapshot.npz last if newer)."""
    series = {}
    for d in sorted(p for p in run.glob(pattern) if p.is_dir()):
        files = sorted((d / "snapshots").glob("*.npz")) if (d / "snapshots").is_dir() else []
        if (d / "final_snapshot.npz").exists():
            files.append(d / "final_snapshot.npz")
        snaps = []
        for f in files:
            try:
                s = Snapshot.load(f)
            except ValueError as e:
                print(f"skipping {e}", file=sys.stderr)
                continue
            if not snaps or s.frame_index > snaps[-1].frame_index:
                snaps.append(s)
        if snaps:
            series[snaps[-1].robot] = snaps
    if not series:
        raise ValueError(f"{run}: no robot folders with snapshots")
    return series


def _transmit(series: list[Snapshot], cfg: CompressionConfig) -> tuple[list[int], Snapshot]:
    """Encode a robot's series, decode each message as a node would; (message sizes, last decoded snapshot)."""
    enc, keyframes, sizes, last = Encoder("bench", cfg), {}, [], None
    for s in series:
        signed = sign(enc.encode(s), _BENCH_KEY)   # as the fleet sends it: the 32-byte HMAC tag is counted
        sizes.append(len(signed))
        h, a = unpack_message(verify(signed, _BENCH_KEY), len(signed), max_body=sys.maxsize)  # ours: no bomb
        snap = decode_snapshot(h, a, keyframes.get(h["base_seq"]) if h["kind"] == "delta" else None)
        if h["kind"] == "key":
            keyframes[h["seq"]] = snap
        last = snap
    return sizes, last


def agreement(fused, reference) -> float:
    """AMI of this fused map's labels against the uncompressed fused map's (same cells, same order)."""
    from sklearn.metrics import adjusted_mutual_info_score
    if not np.array_equal(np.sort(fused.cell_ids), np.sort(reference.cell_ids)):
        return float("nan")
    a, b = np.argsort(fused.cell_ids, kind="stable"), np.argsort(reference.cell_ids, kind="stable")
    return float(adjusted_mutual_info_score(reference.labels[b], fused.labels[a], average_method="max"))


def sweep(series: dict[str, list[Snapshot]], gt, method: str, only: list[str] | None = None) -> list[dict]:
    """Every setting (or those whose name contains one of `only`; the uncompressed reference always first)."""
    rows, reference = [], None
    names = [n for i, n in enumerate(_SETTINGS) if i == 0 or not only or any(o in n for o in only)]
    for name in names:
        cfg = _SETTINGS[name]
        t0 = time.perf_counter()
        sizes, last = [], []
        for robot in sorted(series):
            s, snap = _transmit(series[robot], cfg)
            sizes += s
            last.append(snap)
        fused = fuse_snapshots(last, method)
        if reference is None:
            reference = fused
        rows.append({"setting": name, "bytes_per_exchange": float(np.mean(sizes)),
                     "bytes_last": float(np.mean([len(Encoder("b", cfg).encode(x[-1])) + TAG_BYTES
                                                  for x in series.values()])),
                     "agreement": agreement(fused, reference), "cells": int(len(fused.cell_ids)),
                     "seconds": time.perf_counter() - t0, "config": asdict(cfg)})
        r = rows[-1]
        if gt is not None:
            from eval.metrics import score_map
            r["ami_gt"] = score_map(fused.cell_ids, fused.labels, gt).ami
        r["ami"] = r.get("ami_gt", r["agreement"])  # the study's score: vs ground truth when there is one
        print(f"{name:30s} {r['bytes_per_exchange']:10.0f} B/exchange  {r['bytes_last']:10.0f} B keyframe  "
              f"AMI {r['ami']:.4f}  agreement {r['agreement']:.4f}", flush=True)
    return rows


def _smallest_within(rows: list[dict], tol: float = 0.02, need_agreement: bool = True) -> dict:
    """Smallest setting whose AMI is within ±tol (relative) of uncompressed; with need_agreement also whose map
    agrees with the uncompressed one (agreement ≥ 1 - tol), so a lucky score on a changed map does not count."""
    ref = rows[0]["ami"]
    ok = [r for r in rows if abs(r["ami"] - ref) <= tol * abs(ref)
          and (not need_agreement or r["agreement"] >= 1 - tol)]
    return min(ok, key=lambda r: r["bytes_per_exchange"])


def _plot_curve(rows: list[dict], best: dict, title: str, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.5, 4))
    x = [r["bytes_per_exchange"] for r in rows]
    y = [r["ami"] for r in rows]
    ax.scatter(x, y, s=18)
    for r in rows:
        ax.annotate(r["setting"], (r["bytes_per_exchange"], r["ami"]), fontsize=5, alpha=0.8)
    for f in (0.98, 1.02):
        ax.axhline(f * rows[0]["ami"], ls="--", c="grey", lw=0.8, label="uncompressed AMI ±2%" if f < 1 else None)
    ax.scatter([best["bytes_per_exchange"]], [best["ami"]], s=60, facecolors="none", edgecolors="r",
               label=f"smallest within 2%, same map: {best['bytes_per_exchange']:.0f} B")
    ax.set_xscale("log")
    ax.set_xlabel("bytes per robot per exchange")
    ax.set_ylabel("fused-map AMI")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, type=Path, help="run folder with one sub-folder per robot")
    ap.add_argument("--gt", default=None, help="ground truth npz (cell_ids, classes)")
    ap.add_argument("--dataset", default=None, help="dataset folder: ground truth from its labelled frames")
    ap.add_argument("--method", default=RECOMMENDED)
    ap.add_argument("--only", nargs="+", default=None, metavar="TEXT",
                    help="run only the settings whose name contains one of these (and the uncompressed reference)")
    ap.add_argument("--robots", default="r[0-9]*", help="glob of the robot folders inside --run")
    ap.add_argument("--out", type=Path, default=Path("reports/bandwidth"))
    a = ap.parse_args(argv)
    try:
        series = load_series(a.run, a.robots)
        gt = load_ground_truth(a.gt) if a.gt else (_dataset_ground_truth(a.dataset, series) if a.dataset else None)
    except ValueError as e:
        print(f"bench_bandwidth: {e}", file=sys.stderr)
        return 2
    print(f"{len(series)} robots, {sum(len(s) for s in series.values())} snapshots; AMI "
          f"{'vs ground truth' if gt is not None else 'vs the uncompressed fused map'}")
    rows = sweep(series, gt, a.method, a.only)
    best, by_score = _smallest_within(rows), _smallest_within(rows, need_agreement=False)
    ref = rows[0]
    for what, r in (("AMI within 2% and same map (agreement >= 0.98)", best), ("AMI within 2% only", by_score)):
        print(f"smallest with {what}: {r['setting']} — {r['bytes_per_exchange']:.0f} B/exchange "
              f"({ref['bytes_per_exchange'] / r['bytes_per_exchange']:.1f}x smaller than {ref['bytes_per_exchange']:.0f}),"
              f" AMI {r['ami']:.4f} vs {ref['ami']:.4f}, agreement {r['agreement']:.3f}")
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "bandwidth.json").write_text(json.dumps({"rows": rows, "best": best["setting"],
                                                           "best_by_ami_only": by_score["setting"]}, indent=1))
    _plot_curve(rows, best, f"{a.run.name}: {len(series)} robots, {a.method}", a.out / "bandwidth_curve.png")
    print(f"wrote {a.out / 'bandwidth_curve.png'} and {a.out / 'bandwidth.json'}")
    return 0


def _dataset_ground_truth(dataset: str, series: dict[str, list[Snapshot]]):
    """Majority class per cell over the label votes of every stream of the dataset pooled (as the experiment)."""
    from data.dataset import read_info
    from eval.groundtruth import ground_truth_from_dataset
    cell = next(iter(series.values()))[-1].cell_size
    return ground_truth_from_dataset(Path(dataset), read_info(dataset).streams, cell)


if __name__ == "__main__":
    sys.exit(main())
