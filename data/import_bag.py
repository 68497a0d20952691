r"""Convert a ROS 1 or ROS 2 bag (pure-Python `rosbags`, no ROS install) into one shoal-rgbd/1 stream.

    python data/import_bag.py BAG --rgb /camera/color/image_raw/compressed \
        --depth /camera/aligned_depth_to_color/image_raw --pose /odom \
        --camera-info /camera/color/camera_info --out datasets/mybag

BAG: a ROS 1 .bag file, a ROS 2 bag folder (MCAP or sqlite3 storage) or storage file, or a folder of split bags
(ROS 1 .bag files, or ROS 2 bag folders) read together in time order as one stream.
Colour: sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) or CompressedImage (jpeg, png). Depth: Image
(16UC1 mm, 32FC1 m) or CompressedImage `compressedDepth` (16UC1 or 32FC1). The decoder follows each topic's
message type. Intrinsics: the first sensor_msgs/CameraInfo. Poses: nav_msgs/Odometry, geometry_msgs/PoseStamped,
PoseWithCovarianceStamped or TransformStamped, the vehicle's pose T_world_body; the camera pose written is
T_world_camera = T_world_body · T_body_camera, with T_body_camera composed from the static transforms on
/tf_static between the pose's child frame (Odometry.child_frame_id, or --body-frame) and the colour images'
header.frame_id (or --camera-frame), or given by --body-to-camera. A pose that names no body frame, with no
static transform for the camera, is taken as the camera pose itself.
Each colour image is paired with the depth image and the pose nearest in time (header stamps). A colour image
without depth or pose within --max-dt, an image that does not decode, and a message that does not deserialise
are counted, logged skips. A missing topic or transform, an unsupported encoding, an unreadable bag and an
existing non-empty output folder are errors (exit status 2).
"""
from __future__ import annotations

import argparse
import logging
import shutil
import sys
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterator, Optional

import numpy as np

from data.bag_files import bag_paths, deserialize, open_reader, read_errors, unreadable_part
from data.bag_messages import (POSE_TYPES, BagError, UnsupportedEncoding, body_frame_of, camera_from_info,
                               decode_depth, decode_rgb, frame_name, pose_matrix, short_type, stamp_of)
from data.bag_tf import StaticTransforms, body_to_camera, parse_body_to_camera
from data.dataset import DatasetInfo, check_depth, require_new_output, write_dataset
from data.types import Camera, Frame

log = logging.getLogger("shoal.data")
_TOPIC_TYPES = {"rgb": ("Image", "CompressedImage"), "depth": ("Image", "CompressedImage"), "pose": POSE_TYPES,
               "camera_info": ("CameraInfo",), "tf_static": ("TFMessage",)}


@dataclass(frozen=True)
class BagImportConfig:
    rgb: str
    depth: str
    pose: str
    camera_info: str
    stream: str = "r00"
    depth_scale: float = 0.001        # of the written dataset
    max_dt: float = 0.05              # s: farthest depth image / pose from an RGB stamp that still pairs
    body_to_camera: Optional[np.ndarray] = None   # (4,4) T_body_camera; None = from the static transforms
    tf_static: str = "/tf_static"     # optional topic: a bag without it has no static transforms
    body_frame: str = ""              # '' = the pose messages' child frame
    camera_frame: str = ""            # '' = the colour images' header.frame_id


def _check_topics(reader, cfg: BagImportConfig, bag: Path) -> dict:
    """{role: connection list} (tf_static: [] when the bag has none); BagError naming a missing topic (listing
    what the bag holds) or a topic of the wrong type."""
    have = {c.topic: c.msgtype for c in reader.connections}
    want = {"rgb": cfg.rgb, "depth": cfg.depth, "pose": cfg.pose, "camera_info": cfg.camera_info}
    missing = [f"{role}={t}" for role, t in want.items() if t not in have]
    if missing:
        listing = "\n  ".join(f"{t}  [{m}]" for t, m in sorted(have.items()))
        raise BagError(f"{bag}: topic(s) not in bag: {', '.join(missing)}; available topics:\n  {listing}")
    want["tf_static"] = cfg.tf_static
    for role, topic in want.items():
        if topic in have and short_type(have[topic]) not in _TOPIC_TYPES[role]:
            raise BagError(f"{bag}: {role} topic {topic} is {have[topic]}, need one of "
                           f"{', '.join(_TOPIC_TYPES[role])}")
    return {role: [c for c in reader.connections if c.topic == t] for role, t in want.items()}


# ---------------------------------------------------------------- the side topics

def nearest(stamps: np.ndarray, t: float) -> tuple[int, float]:
    """Index of the stamp nearest t (stamps sorted) and its distance; (-1, inf) when there are none."""
    if stamps.size == 0:
        return -1, np.inf
    i = int(np.searchsorted(stamps, t))
    cands = [j for j in (i - 1, i) if 0 <= j < stamps.size]
    j = min(cands, key=lambda k: abs(stamps[k] - t))
    return j, float(abs(stamps[j] - t))


@dataclass
class _DepthIndex:
    """Depth messages by time: sorted stamps and the raw (still serialised) messages, decoded only when an
    RGB frame pairs with one, so a long bag's depth images are never all held decoded in memory."""
    stamps: np.ndarray
    raw: list            # (connection, serialised bytes) per stamp
    _cached: tuple = field(default=(-1, None), init=False, repr=False)  # consecutive RGB frames share one

    def image(self, reader, i: int) -> np.ndarray:
        """Decoded depth image i (metres); ValueError for an undecodable image, UnsupportedEncoding."""
        if self._cached[0] != i:
            conn, raw = self.raw[i]
            self._cached = (i, decode_depth(reader.deserialize(raw, conn.msgtype), conn.msgtype))
        return self._cached[1]


@dataclass
class _SideTopics:
    camera: Camera
    depth: _DepthIndex
    pose_t: np.ndarray       # sorted stamps
    pose_m: np.ndarray       # (N, 4, 4) T_world_body
    body_frame: str          # of the first pose message; '' when its type names none
    depth_frame: str
    tf: StaticTransforms


def _read_side_topics(reader, conns: dict, skipped: Counter, bag: Path) -> _SideTopics:
    """Camera info, depth index, poses and static transforms, in one pass over the bag."""
    camera, d_t, d_raw, p_t, p_m, frames, tf = None, [], [], [], [], {}, StaticTransforms()
    roles = {c.topic: role for role in ("camera_info", "depth", "pose", "tf_static") for c in conns[role]}
    side = [c for role in ("camera_info", "depth", "pose", "tf_static") for c in conns[role]]
    for conn, t_ns, raw in reader.messages(connections=side):
        msg = deserialize(reader, conn, t_ns, raw, skipped, bag)
        if msg is None:
            continue
        role = roles[conn.topic]   # not conn.id: split parts number their connections alike
        try:
            if role == "tf_static":
                tf.add_message(msg)
            elif role == "camera_info":
                camera = camera or camera_from_info(msg)
            elif role == "depth":
                d_raw.append((conn, raw))
                d_t.append(stamp_of(msg))
                frames.setdefault("depth", frame_name(msg.header.frame_id))
            else:
                p_m.append(pose_matrix(msg))
                p_t.append(stamp_of(msg))
                frames.setdefault("body", body_frame_of(msg))
        except ValueError as e:
            log.warning("%s: %s message at bag time %.3f s skipped: %s", bag, conn.topic, t_ns * 1e-9, e)
    if camera is None:
        raise BagError(f"{bag}: no readable CameraInfo message on {conns['camera_info'][0].topic}")
    od, op = np.argsort(d_t, kind="stable"), np.argsort(p_t, kind="stable")
    return _SideTopics(camera, _DepthIndex(np.asarray(d_t, np.float64)[od], [d_raw[i] for i in od]),
                      np.asarray(p_t, np.float64)[op], np.asarray(p_m).reshape(-1, 4, 4)[op],
                      frames.get("body", ""), frames.get("depth", ""), tf)


def _colour_frame(reader, conns: dict) -> str:
    """header.frame_id of the first colour message that deserialises ('' when none does)."""
    from rosbags.highlevel import AnyReaderError
    for conn, _, raw in reader.messages(connections=conns["rgb"]):
        try:
            return frame_name(reader.deserialize(raw, conn.msgtype).header.frame_id)
        except AnyReaderError:
            continue
    return ""


def _camera_extrinsic(reader, conns: dict, cfg: BagImportConfig, side: _SideTopics, bag: Path) -> np.ndarray:
    """T_body_camera: --body-to-camera, else composed from the static transforms (see data/bag_tf.py)."""
    camera = frame_name(cfg.camera_frame) or _colour_frame(reader, conns)
    if side.depth_frame and camera and side.depth_frame != camera:
        log.warning("%s: depth is in frame %r, colour in %r: depth must be registered to colour (e.g. "
                    "aligned_depth_to_color), pixels are paired one to one", bag, side.depth_frame, camera)
    if cfg.body_to_camera is not None:
        return np.asarray(cfg.body_to_camera, np.float64)
    body = frame_name(cfg.body_frame) or side.body_frame
    return body_to_camera(side.tf, body, camera, f"{bag} ({cfg.tf_static})")


# ---------------------------------------------------------------- frames

def _paired_frames(reader, conns: dict, cfg: BagImportConfig, side: _SideTopics, extr: np.ndarray,
                  skipped: Counter, bag: Path) -> Iterator[Frame]:
    """Frames of the RGB topic paired with the nearest depth image and pose; skips counted into `skipped`.
    Reads from `reader`, which the caller keeps open while this is consumed."""
    camera, depth = side.camera, side.depth

    def skip(n: int, key: str, detail: str) -> None:
        skipped[key] += 1
        log.warning("%s: %s image %d skipped: %s: %s", bag, cfg.rgb, n, key, detail)

    def unsupported(role: str, e: UnsupportedEncoding) -> BagError:   # every frame would fail alike: stop
        return BagError(f"{bag}: {role} topic {getattr(cfg, role)}: unsupported {e}")

    index, last_t = 0, -np.inf
    for n, (conn, t_ns, raw) in enumerate(reader.messages(connections=conns["rgb"])):
        msg = deserialize(reader, conn, t_ns, raw, skipped, bag)
        if msg is None:
            continue
        t = stamp_of(msg)
        try:
            rgb = decode_rgb(msg, conn.msgtype)
        except UnsupportedEncoding as e:
            raise unsupported("rgb", e) from None
        except ValueError as e:
            skip(n, "bad rgb", str(e))
            continue
        if rgb.shape[:2] != (camera.height, camera.width):
            skip(n, "bad rgb", f"size {rgb.shape[1]}x{rgb.shape[0]} != camera {camera.width}x{camera.height}")
            continue
        di, ddt = nearest(depth.stamps, t)
        pi, pdt = nearest(side.pose_t, t)
        if ddt > cfg.max_dt:
            skip(n, "no depth", f"nearest depth {ddt:.3f} s away at t={t:.3f}")
            continue
        if pdt > cfg.max_dt:
            skip(n, "no pose", f"nearest pose {pdt:.3f} s away at t={t:.3f}")
            continue
        try:
            d = depth.image(reader, di)
        except UnsupportedEncoding as e:
            raise unsupported("depth", e) from None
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
        yield Frame(rgb, d, side.pose_m[pi] @ extr, camera, None, t, index, cfg.stream)
        index += 1


def import_bag(bag, out, cfg: BagImportConfig, name: str = "") -> tuple[DatasetInfo, Counter]:
    """Write the bag as a one-stream dataset at `out`; returns its info and the skip counts.

    The reader is a context manager around the whole import: it is closed on every path, including a
    missing topic, a bag without CameraInfo or an error while writing.
    """
    bag = Path(bag)
    require_new_output(out)   # before reading the bag: fail fast
    skipped: Counter = Counter()
    try:
        with open_reader(bag) as reader:
            conns = _check_topics(reader, cfg, bag)
            side = _read_side_topics(reader, conns, skipped, bag)
            extr = _camera_extrinsic(reader, conns, cfg, side, bag)
            frames = _paired_frames(reader, conns, cfg, side, extr, skipped, bag)
            info = write_dataset(out, {cfg.stream: frames}, name=name or bag.stem, camera=side.camera,
                                 depth_scale=cfg.depth_scale)
    except read_errors() as e:   # truncated, corrupt or unsupported file: an error naming it, not a traceback
        raise BagError(f"{unreadable_part(bag)}: cannot read bag (truncated or corrupt?): {e}") from None
    return info, skipped


def import_robot_bags(bags: list[tuple[str, Path]], root: Path, base: BagImportConfig,
                      progress: Callable[[str], None] = print) -> list[Path]:
    """Each (robot, bag) as a one-stream dataset ROOT/<robot>/, its stream named for the robot; an import
    already finished is kept (a rerun resumes), a half-written one (interrupted) starts again."""
    for _, bag in bags:   # a missing bag is named before any import starts
        bag_paths(Path(bag))
    datasets = []
    for name, bag in bags:
        ds = Path(root) / name
        if not (ds / "dataset.json").is_file():
            if ds.exists():   # a half-written import (interrupted): that robot's import starts again
                shutil.rmtree(ds)
            progress(f"importing {bag} as robot {name}")
            info, skipped = import_bag(bag, ds, replace(base, stream=name))
            progress(f"robot {name}: imported, skipped {dict(skipped) or 'nothing'}")
        datasets.append(ds)
    return datasets


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bag", type=Path, help="ROS 1 .bag file, ROS 2 bag folder, or a folder of split bags")
    ap.add_argument("--rgb", required=True, help="colour topic: sensor_msgs/Image or CompressedImage")
    ap.add_argument("--depth", required=True, help="depth topic: sensor_msgs/Image or compressedDepth")
    ap.add_argument("--pose", required=True, help="pose topic: nav_msgs/Odometry or geometry_msgs/PoseStamped, "
                                                   "PoseWithCovarianceStamped, TransformStamped")
    ap.add_argument("--camera-info", required=True, help="sensor_msgs/CameraInfo topic of the colour camera")
    ap.add_argument("--out", type=Path, required=True, help="new (or empty) dataset folder")
    ap.add_argument("--stream", default="r00", help="stream name in the dataset (default r00)")
    ap.add_argument("--max-dt", type=float, default=0.05,
                    help="s: farthest depth image / pose from a colour stamp that still pairs (default 0.05)")
    ap.add_argument("--tf-static", default="/tf_static", help="static transforms topic (default /tf_static)")
    ap.add_argument("--body-frame", default="", help="frame the poses place (default: the pose messages' "
                                                      "child_frame_id; needed for PoseStamped)")
    ap.add_argument("--camera-frame", default="", help="camera optical frame (default: the colour images' "
                                                        "header.frame_id)")
    ap.add_argument("--body-to-camera", type=float, nargs="+", metavar="V",
                    help="T_body_camera, overriding /tf_static: x y z qx qy qz qw (static_transform_publisher's "
                         "order) or 16 numbers, a row-major 4x4; '0 0 0 0 0 0 1' = the pose is the camera's")
    a = ap.parse_args(argv)
    try:
        extr = None if a.body_to_camera is None else parse_body_to_camera(a.body_to_camera)
    except ValueError as e:
        ap.error(str(e))
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    cfg = BagImportConfig(a.rgb, a.depth, a.pose, a.camera_info, stream=a.stream, max_dt=a.max_dt,
                          body_to_camera=extr, tf_static=a.tf_static, body_frame=a.body_frame,
                          camera_frame=a.camera_frame)
    try:
        info, skipped = import_bag(a.bag, a.out, cfg)
    except ValueError as e:   # BagError and the dataset writer's refusals: a message, not a traceback
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    n = sum(1 for _ in (info.root / cfg.stream / "rgb").glob("*.png"))
    print(f"wrote {info.root}: stream {cfg.stream}, {n} frames; skipped {dict(skipped) or 'none'}")


if __name__ == "__main__":
    main()
