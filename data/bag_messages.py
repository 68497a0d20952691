"""Decoders for the ROS messages a robot bag carries: images (raw or compressed), camera info, poses.

The decoder is picked from the connection's message type, never from the user: colour as sensor_msgs/Image
(rgb8, bgr8, rgba8, bgra8, mono8) or sensor_msgs/CompressedImage (jpeg, png); depth as Image (16UC1/mono16 in
millimetres, 32FC1 in metres) or CompressedImage in image_transport's `compressedDepth` (png). A frame whose
bytes do not decode is a ValueError (the importer counts a skip); an encoding this module cannot read at all is
an UnsupportedEncoding (the importer stops with an error: every frame of the topic would fail the same way).
"""
from __future__ import annotations

import struct

import cv2
import numpy as np

from data.geometry import quaternion_to_rotation
from data.types import Camera

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_COMPRESSED_DEPTH_HEADER = 12   # ConfigHeader {int32 format; float32 depthQuantA, depthQuantB} before the png
POSE_TYPES = ("Odometry", "PoseStamped", "PoseWithCovarianceStamped", "TransformStamped")
_RAW_KINDS = {"rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "rgba8": (np.uint8, 4), "bgra8": (np.uint8, 4),
             "mono8": (np.uint8, 1), "16uc1": (np.uint16, 1), "mono16": (np.uint16, 1), "32fc1": (np.float32, 1)}
_COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
_DEPTH_ENCODINGS = ("16uc1", "mono16", "32fc1")


class BagError(ValueError):
    """A bag the importer cannot use as given (missing topic or transform, unsupported encoding, unreadable
    file). The CLI prints it and exits with status 2."""


class UnsupportedEncoding(ValueError):
    """An image encoding or compression format this importer cannot decode."""


def short_type(msgtype: str) -> str:
    """'sensor_msgs/msg/Image' (ROS 2, or ROS 1 as rosbags names it) → 'Image'."""
    return msgtype.rsplit("/", 1)[-1]


def frame_name(frame_id: str) -> str:
    """tf2 ignores a leading slash (ROS 1 bags often write '/base_link')."""
    return str(frame_id).strip().lstrip("/")


def stamp_of(msg) -> float:
    s = msg.header.stamp
    return float(s.sec) + 1e-9 * float(s.nanosec)


def camera_from_info(msg) -> Camera:
    k = np.asarray(msg.k if hasattr(msg, "k") else msg.K, np.float64)
    if k.size != 9 or k[0] <= 0 or k[4] <= 0:
        raise ValueError(f"CameraInfo has no valid intrinsics K={k.tolist()}")
    return Camera(int(msg.width), int(msg.height), float(k[0]), float(k[4]), float(k[2]), float(k[5]))


# ---------------------------------------------------------------- images

def _image_array(msg) -> np.ndarray:
    """Rows of an Image message as (H, W, C) of its pixel type (row padding in `step` removed)."""
    enc = msg.encoding.lower()
    if enc not in _RAW_KINDS:
        raise UnsupportedEncoding(f"image encoding {msg.encoding!r}")
    dt, ch = _RAW_KINDS[enc]
    dt = np.dtype(dt).newbyteorder(">" if msg.is_bigendian else "<")
    h, w = int(msg.height), int(msg.width)
    raw = np.frombuffer(np.asarray(msg.data, np.uint8).tobytes(), np.uint8)
    if raw.size < h * msg.step or msg.step < w * ch * dt.itemsize:
        raise ValueError(f"image data too short for {w}x{h} {msg.encoding} (step {msg.step}, {raw.size} bytes)")
    rows = raw[: h * msg.step].reshape(h, msg.step)[:, : w * ch * dt.itemsize]
    return rows.copy().view(dt).reshape(h, w, ch).astype(dt.newbyteorder("="))


def _imdecode(data: bytes, flags: int, what: str) -> np.ndarray:
    """cv2.imdecode that raises ValueError (a counted skip) for bytes that are not an image."""
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None
    except cv2.error:
        img = None
    if img is None:
        raise ValueError(f"{what}: {len(data)} bytes do not decode")
    return img


def _raw_rgb(msg) -> np.ndarray:
    enc = msg.encoding.lower()
    if enc not in _COLOUR_ENCODINGS:
        raise UnsupportedEncoding(f"colour encoding {msg.encoding!r} (supported: {', '.join(_COLOUR_ENCODINGS)})")
    a = _image_array(msg)
    a = np.repeat(a, 3, axis=2) if a.shape[2] == 1 else a[..., :3]
    return np.ascontiguousarray(a[..., ::-1] if enc.startswith("bgr") else a)


def _compressed_rgb(msg) -> np.ndarray:
    """jpeg/png (format 'jpeg', 'png', or image_transport's 'rgb8; jpeg compressed bgr8'): the codec stores
    BGR order, as OpenCV decodes it; grey, alpha and 16-bit pngs become 8-bit RGB."""
    fmt = msg.format.lower()
    if "compresseddepth" in fmt or (fmt.strip() and not any(c in fmt for c in ("jpeg", "jpg", "png"))):
        raise UnsupportedEncoding(f"colour compression format {msg.format!r} (supported: jpeg, png)")
    bgr = _imdecode(bytes(np.asarray(msg.data, np.uint8)), cv2.IMREAD_COLOR, f"{msg.format or 'compressed'} image")
    return np.ascontiguousarray(bgr[..., ::-1])


def decode_rgb(msg, msgtype: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an Image or CompressedImage message."""
    return _compressed_rgb(msg) if short_type(msgtype) == "CompressedImage" else _raw_rgb(msg)


def _valid_depth(d: np.ndarray) -> np.ndarray:
    """float32 metres, NaN/inf/≤0 → 0 (no depth)."""
    d = np.asarray(d, np.float32)
    return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)


def _raw_depth(msg) -> np.ndarray:
    if msg.encoding.lower() not in _DEPTH_ENCODINGS:
        raise UnsupportedEncoding(f"depth encoding {msg.encoding!r} (supported: 16UC1, mono16 in mm; 32FC1 in m)")
    a = _image_array(msg)[..., 0]
    return _valid_depth(a.astype(np.float32) * (np.float32(0.001) if a.dtype == np.uint16 else np.float32(1.0)))


def _compressed_depth(msg) -> np.ndarray:
    """image_transport's compressedDepth ('16UC1; compressedDepth png', '32FC1; compressedDepth'): a 16-bit png
    after a 12-byte ConfigHeader. 16UC1: the png holds millimetres. 32FC1: quantised inverse depth v,
    depth = depthQuantA / (v - depthQuantB), v = 0 → no depth. A png without the header (the oldest
    recorders) is read as millimetres. A plain 16-bit png ('16UC1; png compressed') is millimetres too."""
    fmt = msg.format.lower()
    enc, cdepth = fmt.split(";")[0].strip(), "compresseddepth" in fmt
    if "rvl" in fmt or enc not in _DEPTH_ENCODINGS or not (cdepth or ("png" in fmt and enc != "32fc1")):
        raise UnsupportedEncoding(f"depth compression format {msg.format!r} (supported: 16UC1 or 32FC1 with "
                                  "compressedDepth png, or 16UC1 png)")
    data = bytes(np.asarray(msg.data, np.uint8))
    header = cdepth and not data.startswith(_PNG_SIGNATURE)
    if header and len(data) <= _COMPRESSED_DEPTH_HEADER:
        raise ValueError(f"compressedDepth message of {len(data)} bytes has no image after its header")
    v = _imdecode(data[_COMPRESSED_DEPTH_HEADER:] if header else data, cv2.IMREAD_UNCHANGED, msg.format)
    if v.ndim != 2 or v.dtype != np.uint16:
        raise ValueError(f"{msg.format}: png is {v.dtype} with shape {v.shape}, expected 16-bit single-channel")
    if enc != "32fc1":
        return _valid_depth(v.astype(np.float32) * np.float32(0.001))
    if not header:
        raise ValueError(f"{msg.format}: 32FC1 depth without the quantisation header")
    qa, qb = struct.unpack_from("<ff", data, 4)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.float32(qa) / (v.astype(np.float32) - np.float32(qb))
    return _valid_depth(np.where(v > 0, d, 0.0))


def decode_depth(msg, msgtype: str) -> np.ndarray:
    """(H, W) float32 metres, 0 = no depth, of an Image or compressedDepth CompressedImage message."""
    return _compressed_depth(msg) if short_type(msgtype) == "CompressedImage" else _raw_depth(msg)


# ---------------------------------------------------------------- poses

def rigid(translation, q_xyzw) -> np.ndarray:
    """4×4 from a translation and a ROS-order (x, y, z, w) quaternion; ValueError for a bad quaternion."""
    q = np.array([q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2]], np.float64)
    t = np.asarray(translation, np.float64)
    if not (np.isfinite(q).all() and np.isfinite(t).all()) or np.linalg.norm(q) < 1e-9:
        raise ValueError("bad pose: non-finite values or zero quaternion")
    m = np.eye(4)
    m[:3, :3] = quaternion_to_rotation(q)
    m[:3, 3] = t
    return m


def transform_matrix(tr) -> np.ndarray:
    """geometry_msgs/Transform → 4×4."""
    t, r = tr.translation, tr.rotation
    return rigid((t.x, t.y, t.z), (r.x, r.y, r.z, r.w))


def pose_matrix(msg) -> np.ndarray:
    """T_world_body of an Odometry, PoseStamped, PoseWithCovarianceStamped or TransformStamped message."""
    if hasattr(msg, "transform"):
        return transform_matrix(msg.transform)
    p = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
    o = p.orientation
    return rigid((p.position.x, p.position.y, p.position.z), (o.x, o.y, o.z, o.w))


def body_frame_of(msg) -> str:
    """The frame a pose message places (Odometry's and TransformStamped's child_frame_id); '' for
    PoseStamped and PoseWithCovarianceStamped, which do not name it."""
    return frame_name(getattr(msg, "child_frame_id", ""))
