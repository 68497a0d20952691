"""Bytes on the wire that a method needs per robot per exchange."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from train.fleet.compression import CompressionConfig
from train.fleet.messages import encode_snapshot
from train.snapshot import Snapshot, TopicDescriptor


def exchange_bytes(snaps: list[Snapshot], with_descriptor: bool = True) -> int:
    """Mean bytes of one robot's uncompressed snapshot message (train/fleet/messages.py).

    Descriptor-based matchings need the topic descriptor and the local map; ID matching needs only the map (its
    message is measured with a one-word placeholder descriptor)."""
    if not with_descriptor:
        snaps = [replace(s, descriptor=TopicDescriptor(np.zeros((s.descriptor.num_topics, 1), np.float32),
                                                       s.descriptor.topic_weights)) for s in snaps]
    sizes = [len(encode_snapshot(s, "eval", "eval", 0, CompressionConfig())) for s in snaps]
    return int(np.mean(sizes)) if sizes else 0
