"""The mission vocabulary: a codebook built label-free from the mission's own imagery before mapping starts.

    python train/vocab.py --dataset DIR [DIR ...] --out V.npz [--frames-per-stream 15] [--visual-words 256]

By default it is built from the first `frames_per_stream` frames of every robot stream of the mission (what a team
can pool before it maps), or from a survey dataset the user names; it is cached under cache/vocab/ and identified by
its content hash, which travels in every snapshot. The simulated training worlds' codebook (`training_vocabulary`)
stays available for comparisons.
"""
from __future__ import annotations

import argparse
import hashlib
import itertools
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterator, Sequence

from data.config_dicts import add_set_argument, config_json, overridden
from data.dataset import iter_frames, read_info
from data.types import Frame
from models.backbone import BackboneConfig, load_backbone
from models.photometric import PhotometricConfig, normalise_frames
from models.vocabulary import VocabConfig, Vocabulary, cached_vocabulary

_TRAINING_WORLD_SEED = 1000   # evaluation worlds use small seeds; this one is reserved for the training-world codebook


@dataclass(frozen=True)
class MissionVocabConfig:
    """Which of the mission's frames the codebook sees: the first N of every stream, interleaved (no labels)."""
    frames_per_stream: int = 15
    codebook: VocabConfig = VocabConfig()


def mission_frames(datasets: Sequence[str | Path], frames_per_stream: int,
                   photometric: PhotometricConfig = PhotometricConfig()) -> Iterator[Frame]:
    """The first frames of every stream of every dataset, interleaved across streams (deterministic), each stream
    through the robots' photometric step (calibrated on its own first frames, as its robot does)."""
    streams = [itertools.islice(normalise_frames(iter_frames(d, s, load_labels=False), photometric), frames_per_stream)
               for d in datasets for s in read_info(d).streams]
    for group in itertools.zip_longest(*streams):
        yield from (f for f in group if f is not None)


def _dataset_key(datasets: Sequence[str | Path]) -> str:
    """Identity of the survey: each dataset's resolved path and its dataset.json."""
    h = hashlib.sha256()
    for d in datasets:
        h.update(str(Path(d).resolve()).encode() + (Path(d) / "dataset.json").read_bytes())
    return h.hexdigest()[:16]


def mission_vocabulary(datasets: Sequence[str | Path], cfg: MissionVocabConfig = MissionVocabConfig(),
                       cache_dir: str = "cache/vocab", photometric: PhotometricConfig = PhotometricConfig()
                       ) -> Vocabulary:
    """The codebook of these datasets' first frames (cached; concurrent callers build it once), after the robots'
    photometric step `photometric` (their RobotConfig's: the words the robots will compute)."""
    datasets = [Path(d) for d in datasets]
    if not datasets:
        raise ValueError("mission vocabulary: no dataset given")
    n_streams = sum(len(read_info(d).streams) for d in datasets)
    codebook = replace(cfg.codebook, max_frames=max(cfg.codebook.max_frames, cfg.frames_per_stream * n_streams))
    key = f"mission:{_dataset_key(datasets)}:{cfg.frames_per_stream}" + ("" if photometric.off else f":{photometric}")
    backbone = load_backbone(BackboneConfig(cut=codebook.backbone_cut))
    return cached_vocabulary(key, lambda: mission_frames(datasets, cfg.frames_per_stream, photometric), backbone,
                             codebook, cache_dir)


def vocabulary_for_dataset(dataset: str | Path, cfg: MissionVocabConfig = MissionVocabConfig(),
                           photometric: PhotometricConfig = PhotometricConfig()) -> Vocabulary:
    """The default: the mission's own vocabulary, from the first frames of the dataset's streams."""
    return mission_vocabulary([dataset], cfg, photometric=photometric)


# --- the simulated training worlds' codebook (the earlier default, kept for comparison) ----------------------

@dataclass(frozen=True)
class _TrainingWorldConfig:
    seed: int = _TRAINING_WORLD_SEED
    envs: tuple = (1, 2)
    preset: str = "small"
    robots: int = 4               # one robot per quadrant, so every quadrant's classes are seen
    frames_per_robot: int = 25
    imagery: tuple = ("sim",)     # ("sim", "photo"): a generic codebook from mixed imagery


def _training_frames(tw: _TrainingWorldConfig):
    """Frames of the training worlds, interleaved across robots, environments and imagery (deterministic)."""
    from data.simulate import simulate_streams
    from data.world import WorldConfig
    streams = []
    for imagery in tw.imagery:
        for env in tw.envs:
            s = simulate_streams(WorldConfig(env=env, preset=tw.preset, seed=tw.seed, imagery=imagery),
                                 n_robots=tw.robots, frames=tw.frames_per_robot)
            streams += list(s.values())
    for group in itertools.zip_longest(*streams):
        yield from (f for f in group if f is not None)


def training_vocabulary(cfg: VocabConfig = VocabConfig(), tw: _TrainingWorldConfig = _TrainingWorldConfig(),
                        cache_dir: str = "cache/vocab") -> Vocabulary:
    key = f"training-world:{tw}" if tw.imagery == ("sim",) else f"training-world:{tw}:mixed"
    n = len(tw.imagery) * len(tw.envs) * tw.robots * tw.frames_per_robot
    cfg = replace(cfg, max_frames=max(cfg.max_frames, n))
    return cached_vocabulary(key, lambda: _training_frames(tw), load_backbone(BackboneConfig(cut=cfg.backbone_cut)),
                             cfg, cache_dir)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", nargs="+", required=True, help="the mission's dataset(s), or a survey dataset")
    ap.add_argument("--out", required=True, help="where to write the vocabulary .npz")
    ap.add_argument("--frames-per-stream", type=int, default=MissionVocabConfig.frames_per_stream)
    ap.add_argument("--visual-words", type=int, default=VocabConfig.num_visual_words, help="k-means codebook size")
    add_set_argument(ap, "MissionVocabConfig", "codebook.hue_bins=12")
    a = ap.parse_args(argv)
    if a.frames_per_stream <= 0:
        ap.error("--frames-per-stream must be positive")
    for d in a.dataset:
        if not (Path(d) / "dataset.json").is_file():
            ap.error(f"{d} is not a shoal-rgbd dataset (no dataset.json)")
    cfg = MissionVocabConfig(a.frames_per_stream, replace(VocabConfig(), num_visual_words=a.visual_words))
    cfg = overridden(ap, cfg, a.set)
    try:
        voc = mission_vocabulary(a.dataset, cfg)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    voc.save(a.out)
    Path(a.out).with_suffix(".config.json").write_text(config_json(cfg))   # which frames and codebook made it
    print(f"wrote {a.out}: {voc.size} words ({voc.num_visual} visual), hash {voc.hash}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
