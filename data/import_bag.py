"""Convert a ROS 1 or ROS 2 bag (pure-Python `rosbags`, no ROS install) into one shoal-rgbd/1 stream.

    python data/import_bag.py BAG --rgb /camera/color/image_raw --depth /camera/depth/image_raw \
        --pose /odom --camera-info /camera/color/camera_info --out datasets/mybag

Reads sensor_msgs/Image (rgb8/bgr8/rgba8/bgra8; depth 16UC1 in mm or 32FC1 in m), the first
sensor_msgs/CameraInfo, and poses from nav_msgs/Odometry or geometry_msgs/PoseStamped. Each RGB image is
paired with the depth image and the pose nearest in time (header stamps); the pose is taken as the
camera's optical frame in the world (OpenCV convention), times an optional fixed body→camera transform.
An RGB frame without depth or pose within `max_dt`, and a message of any of the four topics that does not
deserialise ('bad message'), are counted, logged skips; a missing topic is an error listing the bag's topics,
and an existing non-empty output folder is an error (its old files, e.g. labels, would mix with the bag's).
"""
from __future__ import annotations

import argparse
import logging
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from data.dataset import DatasetInfo, check_depth, require_new_output, write_dataset
from data.geometry import quaternion_to_rotation
from data.types import Camera, Frame

log = logging.getLogger("shoal.data")


@dataclass(frozen=True)
class BagImportConfig:
    rgb: str
    depth: str
    pose: str
    camera_info: str
    stream: str = "r00"
    depth_scale: float = 0.001        # of the written dataset
    max_dt: float = 0.05              # s: farthest depth image / pose from an RGB stamp that still pairs
    body_to_camera: Optional[np.ndarray] = None   # (4,4); None = the pose topic already is the camera pose


def open_reader(bag: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    bag = Path(bag)
    if not bag.exists():
        raise ValueError(f"{bag}: no such bag")
    return AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE))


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


def check_topics(reader, cfg: BagImportConfig, bag: Path) -> dict:
    """{role: connection list}; ValueError naming the missing topics and listing what the bag holds."""
    have = {c.topic: c.msgtype for c in reader.connections}
    want = {"rgb": cfg.rgb, "depth": cfg.depth, "pose": cfg.pose, "camera_info": cfg.camera_info}
    missing = [f"{role}={t}" for role, t in want.items() if t not in have]
    if missing:
        listing = "\n  ".join(f"{t}  [{m}]" for t, m in sorted(have.items()))
        raise ValueError(f"{bag}: topic(s) not in bag: {', '.join(missing)}; available topics:\n  {listing}")
    pose_type = have[cfg.pose].rsplit("/", 1)[-1]
    if pose_type not in ("Odometry", "PoseStamped"):
        raise ValueError(f"{bag}: pose topic {cfg.pose} is {have[cfg.pose]}, need nav_msgs/Odometry or "
                         "geometry_msgs/PoseStamped")
    return {role: [c for c in reader.connections if c.topic == t] for role, t in want.items()}


def stamp_of(msg) -> float:
    s = msg.header.stamp
    return float(s.sec) + 1e-9 * float(s.nanosec)


def camera_from_info(msg) -> Camera:
    k = np.asarray(msg.k if hasattr(msg, "k") else msg.K, np.float64)
    if k.size != 9 or k[0] <= 0 or k[4] <= 0:
        raise ValueError(f"CameraInfo has no valid intrinsics K={k.tolist()}")
    return Camera(int(msg.width), int(msg.height), float(k[0]), float(k[4]), float(k[2]), float(k[5]))


def image_array(msg) -> np.ndarray:
    """Rows of an Image message as (H, W, C) of its pixel type (row padding in `step` removed)."""
    enc = msg.encoding.lower()
    kinds = {"rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "rgba8": (np.uint8, 4), "bgra8": (np.uint8, 4),
             "16uc1": (np.uint16, 1), "mono16": (np.uint16, 1), "32fc1": (np.float32, 1)}
    if enc not in kinds:
        raise ValueError(f"unsupported image encoding {msg.encoding!r}")
    dt, ch = kinds[enc]
    dt = np.dtype(dt).newbyteorder(">" if msg.is_bigendian else "<")
    h, w = int(msg.height), int(msg.width)
    raw = np.frombuffer(np.asarray(msg.data, np.uint8).tobytes(), np.uint8)
    if raw.size < h * msg.step or msg.step < w * ch * dt.itemsize:
        raise ValueError(f"image data too short for {w}x{h} {msg.encoding} (step {msg.step}, {raw.size} bytes)")
    rows = raw[: h * msg.step].reshape(h, msg.step)[:, : w * ch * dt.itemsize]
    return rows.copy().view(dt).reshape(h, w, ch).astype(dt.newbyteorder("="))


def decode_rgb(msg) -> np.ndarray:
    a = image_array(msg)
    enc = msg.encoding.lower()
    a = a[..., :3]
    return np.ascontiguousarray(a[..., ::-1] if enc.startswith("bgr") else a)


def decode_depth(msg) -> np.ndarray:
    """Metres, float32; NaN/inf/≤0 → 0 (no depth). 16UC1/mono16 are millimetres (ROS convention)."""
    a = image_array(msg)[..., 0]
    d = a.astype(np.float32) * (np.float32(0.001) if a.dtype == np.uint16 else np.float32(1.0))
    return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)


def pose_matrix(msg) -> np.ndarray:
    p = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose   # Odometry vs PoseStamped
    o = p.orientation
    q = np.array([o.w, o.x, o.y, o.z], np.float64)
    if not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
        raise ValueError("bad orientation quaternion")
    m = np.eye(4)
    m[:3, :3] = quaternion_to_rotation(q)
    m[:3, 3] = (p.position.x, p.position.y, p.position.z)
    return m


def nearest(stamps: np.ndarray, t: float) -> tuple[int, float]:
    """Index of the stamp nearest t (stamps sorted) and its distance; (-1, inf) when there are none."""
    if stamps.size == 0:
        return -1, np.inf
    i = int(np.searchsorted(stamps, t))
    cands = [j for j in (i - 1, i) if 0 <= j < stamps.size]
    j = min(cands, key=lambda k: abs(stamps[k] - t))
    return j, float(abs(stamps[j] - t))


@dataclass
class DepthIndex:
    """Depth messages by time: sorted stamps and the raw (still serialised) messages, decoded only when an
    RGB frame pairs with one, so a long bag's depth images are never all held decoded in memory."""
    stamps: np.ndarray
    raw: list            # (connection, serialised bytes) per stamp
    _cached: tuple = field(default=(-1, None), init=False, repr=False)  # consecutive RGB frames share one

    def image(self, reader, i: int) -> np.ndarray:
        """Decoded depth image i (metres); ValueError for an undecodable message."""
        if self._cached[0] != i:
            conn, raw = self.raw[i]
            self._cached = (i, decode_depth(reader.deserialize(raw, conn.msgtype)))
        return self._cached[1]


def read_side_topics(reader, conns: dict, skipped: Counter,
                     bag: Path) -> tuple[Camera, DepthIndex, np.ndarray, np.ndarray]:
    """Camera, the depth index (stamps sorted), pose stamps + matrices (sorted)."""
    camera, d_t, d_raw, p_t, p_m = None, [], [], [], []
    side = conns["camera_info"] + conns["depth"] + conns["pose"]
    for conn, t_ns, raw in reader.messages(connections=side):
        msg = deserialize(reader, conn, t_ns, raw, skipped, bag)
        if msg is None:
            continue
        try:
            if conn.topic == conns["camera_info"][0].topic:
                camera = camera or camera_from_info(msg)
            elif conn.topic == conns["depth"][0].topic:
                d_raw.append((conn, raw))
                d_t.append(stamp_of(msg))
            else:
                p_m.append(pose_matrix(msg))
                p_t.append(stamp_of(msg))
        except ValueError as e:
            log.warning("%s: %s message at %.3f skipped: %s", bag, conn.topic, stamp_of(msg), e)
    if camera is None:
        raise ValueError(f"{bag}: no readable CameraInfo message on {conns['camera_info'][0].topic}")
    od, op = np.argsort(d_t, kind="stable"), np.argsort(p_t, kind="stable")
    return (camera, DepthIndex(np.asarray(d_t, np.float64)[od], [d_raw[i] for i in od]),
            np.asarray(p_t, np.float64)[op], np.asarray(p_m).reshape(-1, 4, 4)[op])


def paired_frames(reader, conns: dict, cfg: BagImportConfig, camera: Camera, depth: DepthIndex,
                  p_t: np.ndarray, p_m: np.ndarray, skipped: Counter, bag: Path) -> Iterator[Frame]:
    """Frames of the RGB topic paired with the nearest depth image and pose; skips counted into `skipped`.
    Reads from `reader`, which the caller keeps open while this is consumed."""
    extr = np.eye(4) if cfg.body_to_camera is None else np.asarray(cfg.body_to_camera, np.float64)

    def skip(n: int, key: str, detail: str) -> None:
        skipped[key] += 1
        log.warning("%s: %s image %d skipped: %s: %s", bag, cfg.rgb, n, key, detail)

    index, last_t = 0, -np.inf
    for n, (conn, t_ns, raw) in enumerate(reader.messages(connections=conns["rgb"])):
        msg = deserialize(reader, conn, t_ns, raw, skipped, bag)
        if msg is None:
            continue
        t = stamp_of(msg)
        try:
            rgb = decode_rgb(msg)
        except ValueError as e:
            skip(n, "bad rgb", str(e))
            continue
        if rgb.shape[:2] != (camera.height, camera.width):
            skip(n, "bad rgb", f"size {rgb.shape[1]}x{rgb.shape[0]} != camera {camera.width}x{camera.height}")
            continue
        di, ddt = nearest(depth.stamps, t)
        pi, pdt = nearest(p_t, t)
        if ddt > cfg.max_dt:
            skip(n, "no depth", f"nearest depth {ddt:.3f} s away at t={t:.3f}")
            continue
        if pdt > cfg.max_dt:
            skip(n, "no pose", f"nearest pose {pdt:.3f} s away at t={t:.3f}")
            continue
        try:
            d = depth.image(reader, di)
        except ValueError as e:
            skip(n, "bad depth", f"depth message at {depth.stamps[di]:.3f}: {e}")
            continue
        bad = check_depth(d, camera)
        if bad:
            skip(n, "bad depth", bad)
            continue
        if not t > last_t:
            skip(n, "time not increasing", f"t={t:.6f} after {last_t:.6f}")
            continue
        last_t = t
        yield Frame(rgb, d, p_m[pi] @ extr, camera, None, t, index, cfg.stream)
        index += 1


def import_bag(bag, out, cfg: BagImportConfig, name: str = "") -> tuple[DatasetInfo, Counter]:
    """Write the bag as a one-stream dataset at `out`; returns its info and the skip counts.

    The reader is a context manager around the whole import: it is closed on every path, including a
    missing topic, a bag without CameraInfo or an error while writing.
    """
    from rosbags.highlevel import AnyReaderError
    bag = Path(bag)
    require_new_output(out)   # before reading the bag: fail fast
    skipped: Counter = Counter()
    try:
        with open_reader(bag) as reader:
            conns = check_topics(reader, cfg, bag)
            camera, depth, p_t, p_m = read_side_topics(reader, conns, skipped, bag)
            frames = paired_frames(reader, conns, cfg, camera, depth, p_t, p_m, skipped, bag)
            info = write_dataset(out, {cfg.stream: frames}, name=name or bag.stem, camera=camera,
                                 depth_scale=cfg.depth_scale)
    except AnyReaderError as e:   # unreadable or unsupported bag: a clear error naming it, not a traceback
        raise ValueError(f"{bag}: cannot read bag: {e}") from None
    return info, skipped


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bag", type=Path, help="ROS 1 .bag file or ROS 2 bag directory")
    ap.add_argument("--rgb", required=True)
    ap.add_argument("--depth", required=True)
    ap.add_argument("--pose", required=True, help="nav_msgs/Odometry or geometry_msgs/PoseStamped topic")
    ap.add_argument("--camera-info", required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--stream", default="r00")
    ap.add_argument("--max-dt", type=float, default=0.05)
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    cfg = BagImportConfig(a.rgb, a.depth, a.pose, a.camera_info, stream=a.stream, max_dt=a.max_dt)
    try:
        info, skipped = import_bag(a.bag, a.out, cfg)
    except ValueError as e:
        sys.exit(f"error: {e}")
    n = sum(1 for _ in (info.root / cfg.stream / "rgb").glob("*.png"))
    print(f"wrote {info.root}: stream {cfg.stream}, {n} frames; skipped {dict(skipped) or 'none'}")


if __name__ == "__main__":
    main()
