"""Write one stream of a shoal-rgbd/1 dataset as a ROS bag recorded the way a real robot records it.

    shoal-export-bag datasets/env1-small --stream r00 --out bags/r00 [--storage mcap|sqlite3|ros1]
        [--colour jpeg|png|raw] [--depth raw|compressed] [--jpeg-quality 95]

Colour as CompressedImage (jpeg by default) on /camera/color/image_raw/compressed, depth as raw 16UC1 mm on
/camera/aligned_depth_to_color/image_raw (or compressedDepth png on .../image_raw/compressedDepth), CameraInfo on
/camera/color/camera_info, the vehicle pose as nav_msgs/Odometry (odom → base_link) on /odom, and the camera's
offset only on /tf_static: base_link → camera_link → camera_optical_frame. The body pose written is
T_world_camera · inverse(T_body_camera), so an import (data/import_bag.py) recovers the dataset's camera poses.
No labels are written: bags carry none. Then, e.g.:

    shoal-map --bag r00=bags/r00 --rgb /camera/color/image_raw/compressed \
        --depth /camera/aligned_depth_to_color/image_raw --pose /odom --camera-info /camera/color/camera_info --out OUT
"""
from __future__ import annotations

import argparse
import itertools
import struct
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from data.bag_messages import rigid
from data.dataset import StreamDataset
from data.geometry import rotation_to_quaternion
from data.types import Camera, Frame

_DEPTH_TOPIC = "/camera/aligned_depth_to_color/image_raw"
TOPICS = {"rgb": "/camera/color/image_raw/compressed", "depth": _DEPTH_TOPIC, "pose": "/odom",
          "camera_info": "/camera/color/camera_info"}
_OPTICAL = "camera_optical_frame"
# a downward-looking camera ahead of and below the vehicle's centre (pitched 80°, a little yawed), then the usual
# link → optical rotation (z forward, x right, y down): non-trivial, so a lost /tf_static shows in the poses
CHAIN = (("base_link", "camera_link", rigid((0.30, 0.02, -0.12), (0.0, 0.6427876, 0.0, 0.7660444))
          @ rigid((0, 0, 0), (0.0, 0.0, 0.0436194, 0.9990482))),
         ("camera_link", _OPTICAL, rigid((0.0, 0.015, 0.0), (-0.5, 0.5, -0.5, 0.5))))
T_BODY_CAMERA = CHAIN[0][2] @ CHAIN[1][2]


@dataclass(frozen=True)
class ExportConfig:
    storage: str = "mcap"        # mcap | sqlite3 | ros1
    colour: str = "jpeg"         # jpeg | png | raw (rgb8 Image)
    depth: str = "raw"           # raw (16UC1 mm Image) | compressed (compressedDepth png)
    jpeg_quality: int = 95


def topics(cfg: ExportConfig) -> dict:
    """The bag's topics by role (the names shoal-map --bag and import_bag take)."""
    rgb = "/camera/color/image_raw" + ("" if cfg.colour == "raw" else "/compressed")
    return {**TOPICS, "rgb": rgb, "depth": _DEPTH_TOPIC + ("/compressedDepth" if cfg.depth == "compressed" else "")}


def typestore(ros1: bool):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:   # Noetic's store lacks tf2_msgs; the writer stores the definition in the bag, as rosbag does
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return ts


class Messages:
    """Message builders for one typestore (ROS 1 names CameraInfo's matrices in capitals and stamps a seq)."""

    def __init__(self, ts, ros1: bool):
        self.T, self.ros1 = ts.types, ros1

    def header(self, t: float, frame: str):
        ns = int(round(t * 1e9))
        stamp = self.T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
        return self.T["std_msgs/msg/Header"](**(dict(seq=0) if self.ros1 else {}), stamp=stamp, frame_id=frame)

    def camera_info(self, t: float, c: Camera):
        T = self.T
        k = [c.fx, 0, c.cx, 0, c.fy, c.cy, 0, 0, 1]
        p = [c.fx, 0, c.cx, 0, 0, c.fy, c.cy, 0, 0, 0, 1, 0]
        mats = zip(("D", "K", "R", "P") if self.ros1 else ("d", "k", "r", "p"),
                   (np.zeros(5), np.array(k, np.float64), np.eye(3).ravel(), np.array(p, np.float64)))
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return T["sensor_msgs/msg/CameraInfo"](header=self.header(t, _OPTICAL), height=c.height, width=c.width,
                                               distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi,
                                               **dict(mats))

    def image(self, t: float, encoding: str, a: np.ndarray):
        a = np.ascontiguousarray(a)
        return self.T["sensor_msgs/msg/Image"](header=self.header(t, _OPTICAL), height=a.shape[0], width=a.shape[1],
                                               encoding=encoding, is_bigendian=0, step=a.nbytes // a.shape[0],
                                               data=a.view(np.uint8).ravel())

    def compressed(self, t: float, fmt: str, data: bytes):
        return self.T["sensor_msgs/msg/CompressedImage"](header=self.header(t, _OPTICAL), format=fmt,
                                                         data=np.frombuffer(data, np.uint8))

    def pose(self, m: np.ndarray):
        T, (w, x, y, z) = self.T, rotation_to_quaternion(m[:3, :3])
        return T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=m[0, 3], y=m[1, 3], z=m[2, 3]),
                                           orientation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))

    def odometry(self, t: float, body: np.ndarray):
        T, cov = self.T, np.zeros(36)
        zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        return T["nav_msgs/msg/Odometry"](
            header=self.header(t, "odom"), child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(body), covariance=cov),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=cov))

    def tf_static(self, t: float):
        T = self.T

        def transform(m):
            p = self.pose(m)
            return T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](
                x=p.position.x, y=p.position.y, z=p.position.z), rotation=p.orientation)
        return T["tf2_msgs/msg/TFMessage"](transforms=[T["geometry_msgs/msg/TransformStamped"](
            header=self.header(t, parent), child_frame_id=child, transform=transform(m)) for parent, child, m in CHAIN])


def encode(img: np.ndarray, ext: str, params=()) -> bytes:
    ok, buf = cv2.imencode(ext, img, list(params))
    if not ok:
        raise ValueError(f"could not encode a {ext} image")
    return buf.tobytes()


def _colour_message(m: Messages, fr: Frame, cfg: ExportConfig) -> tuple[str, object]:
    bgr = np.ascontiguousarray(fr.rgb[..., ::-1])   # what image_transport's codecs store
    if cfg.colour == "raw":
        return "sensor_msgs/msg/Image", m.image(fr.t, "rgb8", fr.rgb)
    data = encode(bgr, ".png") if cfg.colour == "png" else \
        encode(bgr, ".jpg", (cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality))
    return "sensor_msgs/msg/CompressedImage", m.compressed(fr.t, f"rgb8; {cfg.colour} compressed bgr8", data)


def _depth_message(m: Messages, fr: Frame, cfg: ExportConfig) -> tuple[str, object]:
    d = np.where(np.isfinite(fr.depth), fr.depth, 0.0)
    mm = np.clip(np.round(d * 1000.0), 0, 65535).astype(np.uint16)
    if cfg.depth == "raw":
        return "sensor_msgs/msg/Image", m.image(fr.t, "16UC1", mm)
    # compressed_depth_image_transport's ConfigHeader (format, depthQuantA, depthQuantB; unused for 16UC1), png
    data = struct.pack("<iff", 0, 0.0, 0.0) + encode(mm, ".png")
    return "sensor_msgs/msg/CompressedImage", m.compressed(fr.t, "16UC1; compressedDepth png", data)


def _frame_messages(m: Messages, fr: Frame, cfg: ExportConfig, names: dict):
    """(topic, msgtype, msg) of one frame, all stamped at its time, as a driver and the odometry publish them."""
    yield names["camera_info"], "sensor_msgs/msg/CameraInfo", m.camera_info(fr.t, fr.camera)
    yield (names["rgb"], *_colour_message(m, fr, cfg))
    yield (names["depth"], *_depth_message(m, fr, cfg))
    yield names["pose"], "nav_msgs/msg/Odometry", m.odometry(fr.t, fr.pose @ np.linalg.inv(T_BODY_CAMERA))


def _open_writer(out: Path, storage: str):
    if storage == "ros1":
        from rosbags.rosbag1 import Writer
        return Writer(out)
    from rosbags.rosbag2 import StoragePlugin, Writer
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    return Writer(out, version=9, storage_plugin=plugin)


def export_bag(dataset, stream: str, out, cfg: ExportConfig = ExportConfig(), max_frames: int | None = None) -> int:
    """Write the stream's first `max_frames` frames (None: all) as a bag at `out`; returns the frames written."""
    out = Path(out)
    if cfg.storage not in ("mcap", "sqlite3", "ros1") or cfg.colour not in ("jpeg", "png", "raw") \
            or cfg.depth not in ("raw", "compressed"):
        raise ValueError(f"unsupported export {cfg}")
    if out.exists():
        raise ValueError(f"{out}: already exists; choose another --out or delete it")
    ros1 = cfg.storage == "ros1"
    ts, names, n = typestore(ros1), topics(cfg), 0
    m, ser = Messages(ts, ros1), (ts.serialize_ros1 if ros1 else ts.serialize_cdr)
    frames = StreamDataset(dataset, stream, load_labels=False)
    with _open_writer(out, cfg.storage) as w:
        conns = {}

        def write(topic: str, msgtype: str, msg, t: float, **kw) -> None:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts, **kw)
            w.write(conns[topic], int(round(t * 1e9)), bytes(ser(msg, msgtype)))
        for fr in itertools.islice(frames, max_frames):
            if n == 0:   # latched once at the start, as robot_state_publisher does
                write("/tf_static", "tf2_msgs/msg/TFMessage", m.tf_static(fr.t), fr.t,
                      **(dict(latching=1) if ros1 else {}))
            for topic, msgtype, msg in _frame_messages(m, fr, cfg, names):
                write(topic, msgtype, msg, fr.t)
            n += 1
    if n == 0:
        raise ValueError(f"{dataset}/{stream}: no readable frames to export")
    return n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path, help="a shoal-rgbd/1 dataset")
    ap.add_argument("--stream", default="r00")
    ap.add_argument("--out", type=Path, required=True, help="the bag: a ROS 2 folder, or a ROS 1 .bag file")
    ap.add_argument("--storage", choices=("mcap", "sqlite3", "ros1"), default="mcap")
    ap.add_argument("--colour", choices=("jpeg", "png", "raw"), default="jpeg")
    ap.add_argument("--depth", choices=("raw", "compressed"), default="raw")
    ap.add_argument("--jpeg-quality", type=int, default=95)
    ap.add_argument("--max-frames", type=int, default=None)
    a = ap.parse_args(argv)
    cfg = ExportConfig(a.storage, a.colour, a.depth, a.jpeg_quality)
    try:
        n = export_bag(a.dataset, a.stream, a.out, cfg, a.max_frames)
    except ValueError as e:   # no dataset or stream, an existing output: a message, not a traceback
        print(f"error: {e}", file=sys.stderr)
        return 2
    t = topics(cfg)
    print(f"wrote {a.out}: {n} frames of {a.dataset}/{a.stream}\n  topics: --rgb {t['rgb']} --depth {t['depth']} "
          f"--pose {t['pose']} --camera-info {t['camera_info']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
