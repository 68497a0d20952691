"""The mission vocabulary: built once from *training* worlds (both environments, their own seed — never an
evaluation world), cached under cache/vocab/ and identified by its content hash."""
from __future__ import annotations

import itertools
from dataclasses import dataclass

from models.backbone import BackboneConfig, load_backbone
from models.vocabulary import VocabConfig, Vocabulary, cached_vocabulary

TRAINING_WORLD_SEED = 1000   # evaluation worlds use small seeds; this one is reserved for the vocabulary


@dataclass(frozen=True)
class TrainingWorldConfig:
    seed: int = TRAINING_WORLD_SEED
    envs: tuple = (1, 2)
    preset: str = "small"
    robots: int = 4               # one robot per quadrant, so every quadrant's classes are seen
    frames_per_robot: int = 25


def training_frames(tw: TrainingWorldConfig):
    """Frames of the training worlds, interleaved across robots and environments (deterministic)."""
    from data.simulate import simulate_streams
    from data.world import WorldConfig
    streams = []
    for env in tw.envs:
        s = simulate_streams(WorldConfig(env=env, preset=tw.preset, seed=tw.seed), n_robots=tw.robots,
                             frames=tw.frames_per_robot)
        streams += list(s.values())
    for group in itertools.zip_longest(*streams):
        yield from (f for f in group if f is not None)


def training_vocabulary(cfg: VocabConfig = VocabConfig(), tw: TrainingWorldConfig = TrainingWorldConfig(),
                        cache_dir: str = "cache/vocab") -> Vocabulary:
    key = f"training-world:{tw}"
    return cached_vocabulary(key, lambda: training_frames(tw), load_backbone(BackboneConfig(cut=cfg.backbone_cut)),
                             cfg, cache_dir)


def vocabulary_for_dataset(dataset: str, cfg: VocabConfig = VocabConfig()) -> Vocabulary:
    """Every dataset (any environment) shares the training-world vocabulary; the dataset itself is never used."""
    return training_vocabulary(cfg)
