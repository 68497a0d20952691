"""Opening bags with rosbags' AnyReader: one file or folder, or a folder of split parts read as one stream,
and the errors a truncated or corrupt file raises, turned into a BagError naming the file."""
from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path

from data.bag_messages import BagError

log = logging.getLogger("shoal.data")
_ROS2_STORAGE = (".mcap", ".db3")


def bag_paths(bag: Path) -> list[Path]:
    """What AnyReader opens for BAG: itself (a .bag file, a ROS 2 bag folder or storage file), or the split
    parts in a folder: its .bag files, or its ROS 2 bag folders and storage files (sorted by name)."""
    if not bag.exists():
        raise BagError(f"{bag}: no such bag")
    if bag.is_file() or (bag / "metadata.yaml").is_file():
        return [bag]
    ros1 = sorted(p for p in bag.iterdir() if p.is_file() and p.suffix == ".bag")
    ros2 = sorted(p for p in bag.iterdir()
                  if (p / "metadata.yaml").is_file() or (p.is_file() and p.suffix in _ROS2_STORAGE))
    if ros1 and ros2:
        raise BagError(f"{bag}: holds both ROS 1 (.bag) and ROS 2 bags; give one kind per folder")
    if not (ros1 or ros2):
        raise BagError(f"{bag}: not a bag, and holds no .bag files, ROS 2 bag folders (metadata.yaml) or "
                       ".mcap/.db3 files")
    return ros1 or ros2


def open_reader(bag: Path):
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore
    try:
        return AnyReader(bag_paths(Path(bag)), default_typestore=get_typestore(Stores.ROS2_HUMBLE))
    except (AnyReaderError, FileNotFoundError) as e:
        raise BagError(f"{bag}: cannot read bag: {e}") from None


def read_errors() -> tuple:
    """What rosbags raises for a truncated or corrupt file (the ROS 1 reader's errors while iterating, and
    sqlite's, are not wrapped in AnyReaderError)."""
    import sqlite3
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error
    return AnyReaderError, Reader1Error, Reader2Error, sqlite3.DatabaseError


def unreadable_part(bag: Path) -> Path:
    """The first split part that does not open on its own, else BAG itself: the error names the file."""
    parts = bag_paths(bag) if bag.is_dir() else [bag]
    for part in parts if len(parts) > 1 else ():
        try:
            with open_reader(part):
                pass
        except (BagError, *read_errors()):
            return part
    return bag


def deserialize(reader, conn, t_ns: int, raw, skipped: Counter, bag: Path):
    """The message, or None after a counted, logged 'bad message' skip: one corrupt message must not end the
    import. Its header is unreadable, so the log names the bag's record time."""
    from rosbags.highlevel import AnyReaderError   # what rosbags raises for undecodable bytes
    try:
        return reader.deserialize(raw, conn.msgtype)
    except AnyReaderError as e:
        skipped["bad message"] += 1
        log.warning("%s: %s message at bag time %.3f s skipped: bad message: %s", bag, conn.topic, t_ns * 1e-9, e)
        return None
