"""How much a camera moves the words: the share of blocks whose visual, hue and intensity word changes between two
renderings of the same frames (an ideal world and the same world with other cameras: the same poses).

    shoal-word-shift --ideal datasets/robustness/env1-small-seed1-f35 \
        --other datasets/robustness/env1-small-seed1-f35-strong [--frames 10] [--set codebook.colour_reference=frame]

Both are read through the ideal world's mission vocabulary (`--set` changes its MissionVocabConfig), and only blocks
inside the words' image border count. Why it matters: docs/decisions/camera-invariant-words.md.
"""
from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import numpy as np

from data.config_dicts import add_set_argument, overridden
from data.dataset import iter_frames, read_info
from data.geometry import pixel_grid
from models.words import WORD_KINDS, WordExtractor, WordsConfig, inside_border
from train.vocab import MissionVocabConfig, mission_vocabulary


def changed_share(ideal: Path, other: Path, extractor: WordExtractor, frames: int) -> np.ndarray:
    """(3,) share of blocks whose word of each kind differs between the two worlds' same frames."""
    changed, total = np.zeros(3), 0
    for s in read_info(ideal).streams:
        a, b = (list(itertools.islice(iter_frames(d, s, load_labels=False), frames)) for d in (ideal, other))
        cam = a[0].camera
        inner = inside_border(pixel_grid(cam, extractor.stride), cam.width, cam.height, extractor.cfg.border_px)
        for x, y in zip(extractor.grid_ids(a), extractor.grid_ids(b)):
            changed += (x[:, inner] != y[:, inner]).sum(axis=1)
            total += int(inner.sum())
    return changed / max(total, 1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ideal", type=Path, required=True)
    ap.add_argument("--other", type=Path, nargs="+", required=True)
    ap.add_argument("--frames", type=int, default=10, help="each robot's first N frames")
    add_set_argument(ap, "MissionVocabConfig", "codebook.cnn_input=grey-world")
    a = ap.parse_args(argv)
    for d in [a.ideal, *a.other]:
        if not (d / "dataset.json").is_file():
            ap.error(f"{d} is not a shoal-rgbd dataset (no dataset.json)")
    if a.frames < 1:
        ap.error("--frames must be positive")
    cfg = overridden(ap, MissionVocabConfig(), a.set)
    ex = WordExtractor(mission_vocabulary([a.ideal], cfg), WordsConfig())
    for d in a.other:
        if read_info(d).streams != read_info(a.ideal).streams:
            print(f"error: {d} has other streams than {a.ideal}", file=sys.stderr)
            return 2
        share = changed_share(a.ideal, d, ex, a.frames)
        print(f"{d.name}: " + ", ".join(f"{k} {v:.3f}" for k, v in zip(WORD_KINDS, share)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
