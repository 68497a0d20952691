"""The robot: online training of its topic model (Lightning), snapshots, team topics; its side of the fleet in train/fleet/."""

__all__ = ["fleet", "callbacks", "config", "mapstore", "module", "online", "snapshot", "stream", "teamtopics",
           "vocab"]
