"""The on-disk dataset format `shoal-rgbd/1`: writer, reader and a torch IterableDataset over one stream.

    DATASET/dataset.json   {"format": "shoal-rgbd/1", "name", "camera": {...}, "depth_scale", "classes", "streams"}
    DATASET/r00/poses.csv  frame,t,x,y,z,qw,qx,qy,qz  (camera-to-world, OpenCV camera convention)
    DATASET/r00/rgb/000000.png     8-bit RGB (an alpha channel is ignored)
    DATASET/r00/depth/000000.png   16-bit, metres = value × depth_scale, 0 = no depth
    DATASET/r00/labels/000000.png  optional per stream, 8- or 16-bit, the type's largest value = unlabelled;
                                   a stream with a labels/ folder needs one for every frame
    DATASET/r00/poses_true.csv     optional, as poses.csv: the true poses where poses.csv holds the robot's own
                                   estimate (a simulated robot's drift); only the ground truth reads it

Bad frames (corrupt/missing PNG, grey or 16-bit RGB, depth NaN/zero/wrong size, a missing label PNG in a
labelled stream, missing or malformed pose row, ...) are skipped, logged and counted once, under one reason,
in `StreamDataset.skipped`; a bad dataset.json or poses.csv header is a ValueError.
"""
from __future__ import annotations

import collections
import csv
import json
import logging
import re
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator, Mapping, Optional

import cv2
import numpy as np
from torch.utils.data import IterableDataset, get_worker_info

from data.geometry import quaternion_to_rotation, rotation_to_quaternion
from data.types import UNLABELLED, Camera, Frame

_FORMAT = "shoal-rgbd/1"
_POSE_HEADER = ["frame", "t", "x", "y", "z", "qw", "qx", "qy", "qz"]
_TRUE_POSES = "poses_true.csv"
log = logging.getLogger("shoal.data")


@dataclass
class DatasetInfo:
    root: Path
    name: str
    camera: Camera
    depth_scale: float
    classes: Optional[list]
    streams: list


# ---------------------------------------------------------------- poses

def pose_row(index: int, t: float, pose: np.ndarray) -> list:
    q = rotation_to_quaternion(pose[:3, :3])
    return [index, repr(float(t)), *(repr(float(v)) for v in pose[:3, 3]), *(repr(float(v)) for v in q)]


def _parse_pose_row(row: list) -> tuple[int, float, np.ndarray]:
    """ValueError for a malformed row (wrong length, not numbers, zero quaternion)."""
    if len(row) != 9:
        raise ValueError(f"expected 9 columns, got {len(row)}")
    idx, vals = int(row[0]), np.array([float(v) for v in row[1:]])
    if not np.isfinite(vals).all() or np.linalg.norm(vals[4:]) < 1e-9:
        raise ValueError("non-finite values or zero quaternion")
    pose = np.eye(4)
    pose[:3, :3] = quaternion_to_rotation(vals[4:])
    pose[:3, 3] = vals[1:4]
    return idx, float(vals[0]), pose


def read_poses(path: Path) -> tuple[dict[int, tuple[float, np.ndarray]], dict[int, str]]:
    """{frame: (t, pose)} and {frame: what is wrong} for malformed rows (logged here, counted by the reader
    when it skips the frame). A row whose frame column is unreadable names no frame: it is only logged, and
    its frame counts as a missing pose row."""
    if not path.is_file():
        raise ValueError(f"{path}: missing poses.csv")
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or [c.strip() for c in rows[0]] != _POSE_HEADER:
        raise ValueError(f"{path}: header must be {','.join(_POSE_HEADER)}")
    poses, bad = {}, {}
    for n, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        try:
            idx, t, pose = _parse_pose_row(row)
            poses[idx] = (t, pose)
        except ValueError as e:
            log.warning("%s line %d: bad pose row (%s), skipped", path, n, e)
            frame = row[0].strip()
            if frame.isdigit():
                bad[int(frame)] = f"line {n}: {e}"
    return poses, bad


# ---------------------------------------------------------------- writing

def _encode_depth(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """uint16 depth units; non-finite, ≤ 0 or out-of-range depth becomes 0 (= no depth), never a clipped value."""
    d = np.asarray(depth, np.float64) / depth_scale
    ok = np.isfinite(d) & (d > 0) & (d < 65535.5)
    return np.where(ok, np.round(np.where(ok, d, 0)), 0).astype(np.uint16)


def _label_dtype(classes: Optional[list], labels: np.ndarray) -> type:
    n = len(classes) if classes else int(labels.max(initial=0)) + 1
    return np.uint8 if n < 255 else np.uint16


def _encode_labels(labels: np.ndarray, dtype: type) -> np.ndarray:
    top = np.iinfo(dtype).max
    lab = np.asarray(labels)
    if lab.max(initial=0) >= top:
        raise ValueError(f"label id {int(lab.max())} does not fit {np.dtype(dtype).name} (max {top} = unlabelled)")
    return np.where(lab < 0, top, lab).astype(dtype)


_WRITER_THREADS = 2   # PNG encoders beside the frame producer (2 cores here)


def _write_png(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise ValueError(f"could not write {path}")


def _write_frame(sdir: Path, frame: Frame, depth_scale: float, ldtype: Optional[type]) -> None:
    name = f"{frame.index:06d}.png"
    _write_png(sdir / "rgb" / name, cv2.cvtColor(np.ascontiguousarray(frame.rgb), cv2.COLOR_RGB2BGR))
    _write_png(sdir / "depth" / name, _encode_depth(frame.depth, depth_scale))
    if frame.labels is not None:
        (sdir / "labels").mkdir(exist_ok=True)
        _write_png(sdir / "labels" / name, _encode_labels(frame.labels, ldtype or _label_dtype(None, frame.labels)))


def _check_labelled(sdir: Path, frame: Frame, labelled: Optional[bool]) -> bool:
    """Whether the stream is labelled (fixed by its first frame). A reader skips a labelled stream's frames
    that lack a label PNG, so a stream mixing both is refused here rather than silently losing frames."""
    has = frame.labels is not None
    if labelled is not None and has != labelled:
        raise ValueError(f"{sdir.name} frame {frame.index}: {'has' if has else 'lacks'} labels, unlike the "
                         "stream's first frame; give every frame labels (UNLABELLED where unknown) or none")
    return has


def _write_stream(sdir: Path, frames: Iterable[Frame], depth_scale: float, classes: Optional[list],
                 progress: Optional[Callable[[int], None]] = None) -> Optional[Camera]:
    """Write one stream; returns the camera of its frames (all frames must share it)."""
    (sdir / "rgb").mkdir(parents=True, exist_ok=True)
    (sdir / "depth").mkdir(exist_ok=True)
    camera, last_t, labelled, true_rows = None, -np.inf, None, []
    ldtype = np.uint8 if classes is not None and len(classes) < 255 else (np.uint16 if classes else None)
    # PNG encoding (cv2 releases the GIL) overlaps with producing the next frame: the renderer's speed, not
    # the encoder's, sets the pace. A bounded queue keeps memory flat; a failed write surfaces at the next frame.
    pending: collections.deque = collections.deque()
    with open(sdir / "poses.csv", "w", newline="") as f, ThreadPoolExecutor(max_workers=_WRITER_THREADS) as pool:
        w = csv.writer(f)
        w.writerow(_POSE_HEADER)
        for n, fr in enumerate(frames):
            camera = camera or fr.camera
            if fr.camera != camera:
                raise ValueError(f"{sdir.name} frame {fr.index}: camera differs from the stream's first frame")
            if not fr.t > last_t:
                raise ValueError(f"{sdir.name} frame {fr.index}: time stamp {fr.t} not after {last_t}")
            last_t = fr.t
            labelled = _check_labelled(sdir, fr, labelled)
            pending.append(pool.submit(_write_frame, sdir, fr, depth_scale, ldtype))
            while len(pending) > 2 * _WRITER_THREADS or (pending and pending[0].done()):
                pending.popleft().result()
            w.writerow(pose_row(fr.index, fr.t, fr.pose))
            if n > 0 and (fr.true_pose is not None) != bool(true_rows):
                raise ValueError(f"{sdir.name} frame {fr.index}: true_pose given for some frames only")
            if fr.true_pose is not None:
                true_rows.append(pose_row(fr.index, fr.t, fr.true_pose))
            if progress:
                progress(n + 1)
        while pending:
            pending.popleft().result()
    if true_rows:
        with open(sdir / _TRUE_POSES, "w", newline="") as f:
            csv.writer(f).writerows([_POSE_HEADER, *true_rows])
    return camera


def _write_info(root: Path, name: str, camera: Camera, depth_scale: float, streams: list,
               classes: Optional[list]) -> None:
    info = {"format": _FORMAT, "name": name, "camera": camera.to_dict(), "depth_scale": depth_scale,
            "streams": list(streams)}
    if classes is not None:
        info["classes"] = list(classes)
    (root / "dataset.json").write_text(json.dumps(info, indent=2) + "\n")


def require_new_output(root) -> Path:
    """ValueError unless root is absent or an empty folder: writing into an old dataset would keep its
    stale files (label PNGs, extra frames) next to the new ones, a silently wrong dataset."""
    root = Path(root)
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise ValueError(f"{root}: already exists and is not empty (an old dataset's files would mix with the "
                         "new ones); choose another output folder or delete it")
    return root


def write_dataset(root, streams: Mapping[str, Iterable[Frame]], name: str = "", camera: Optional[Camera] = None,
                  depth_scale: float = 0.001, classes: Optional[list] = None,
                  progress: Optional[Callable[[str, int], None]] = None) -> DatasetInfo:
    """Write streams {name: frames} under root; dataset.json is written last, so a half-written dataset
    is recognisably incomplete."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    for sname, frames in streams.items():
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", sname):
            raise ValueError(f"stream name {sname!r}: use letters, digits, _ . - only")
        cb = (lambda n, s=sname: progress(s, n)) if progress else None
        cam = _write_stream(root / sname, frames, depth_scale, classes, cb)
        camera = camera or cam
        if cam is not None and cam != camera:
            raise ValueError(f"stream {sname}: camera {cam} differs from the dataset camera {camera}")
    if camera is None:
        raise ValueError(f"{root}: no frames written and no camera given")
    _write_info(root, name or root.name, camera, depth_scale, list(streams), classes)
    return read_info(root)


# ---------------------------------------------------------------- reading

def read_info(root) -> DatasetInfo:
    root = Path(root)
    path = root / "dataset.json"
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: missing (not a {_FORMAT} dataset, or writing did not finish)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: invalid JSON ({e})") from None
    if d.get("format") != _FORMAT:
        raise ValueError(f"{path}: format is {d.get('format')!r}, expected {_FORMAT!r}")
    try:
        scale = float(d["depth_scale"])
        streams = [str(s) for s in d["streams"]]
        camera = Camera.from_dict(d["camera"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: bad or missing field ({e})") from None
    if not scale > 0:
        raise ValueError(f"{path}: depth_scale must be positive, got {scale}")
    return DatasetInfo(root, str(d.get("name", root.name)), camera, scale, d.get("classes"), streams)


def _frame_number(p: Path) -> Optional[int]:
    return int(p.stem) if p.stem.isdigit() else None


def check_depth(depth: Optional[np.ndarray], camera: Camera) -> Optional[str]:
    """Reason a depth image is unusable, or None. NaN/inf pixels are a per-pixel 'no depth', not a skip."""
    if depth is None:
        return "depth unreadable"
    if depth.shape != (camera.height, camera.width):
        return f"depth size {depth.shape[1]}x{depth.shape[0]} != camera {camera.width}x{camera.height}"
    if not (np.isfinite(depth) & (depth > 0)).any():
        return "depth all zero or NaN"
    return None


def _check_rgb(raw: Optional[np.ndarray], camera: Camera) -> Optional[str]:
    """Reason an RGB PNG read unchanged is unusable, or None. Grey or 16-bit images are refused, not
    silently converted; a 4th (alpha) channel is allowed and dropped, as the bag importer does."""
    if raw is None:
        return "missing or unreadable"
    if raw.dtype != np.uint8 or raw.ndim != 3 or raw.shape[2] not in (3, 4):
        return f"not 8-bit colour ({raw.dtype}, shape {raw.shape})"
    if raw.shape[:2] != (camera.height, camera.width):
        return f"size {raw.shape[1]}x{raw.shape[0]} != camera {camera.width}x{camera.height}"
    return None


def _decode_labels(raw: np.ndarray) -> Optional[np.ndarray]:
    if raw.ndim != 2 or raw.dtype not in (np.uint8, np.uint16):
        return None
    top = np.iinfo(raw.dtype).max
    return np.where(raw == top, UNLABELLED, raw.astype(np.int32)).astype(np.int32)


class StreamDataset(IterableDataset):
    """Frames of one stream in time order. `skipped` counts skipped frames per reason (last pass).

    Use with DataLoader(batch_size=None, num_workers=0): frames are a time series, order matters. true_poses: frames
    carry the stream's true poses (poses_true.csv) where it has them, else its poses.csv (the ground truth's view).
    """

    def __init__(self, root, stream: str, load_labels: bool = True, load_rgb: bool = True, true_poses: bool = False):
        super().__init__()
        self.info = read_info(root)
        if stream not in self.info.streams:
            raise ValueError(f"{self.info.root}: no stream {stream!r}; streams: {self.info.streams}")
        self.stream, self.dir, self.load_labels, self.load_rgb = stream, self.info.root / stream, load_labels, load_rgb
        self.pose_file = _TRUE_POSES if true_poses and (self.dir / _TRUE_POSES).is_file() else "poses.csv"
        self.skipped: Counter = Counter()

    def skip(self, n: int, key: str, detail: str = "", file: Optional[Path] = None) -> None:
        """Count under `key` (e.g. "bad depth") and log the frame, the file and what is wrong."""
        self.skipped[key] += 1
        log.warning("%s/%s frame %06d skipped: %s%s%s", self.info.root.name, self.stream, n, key,
                    f": {detail}" if detail else "", f" ({file})" if file else "")

    def frame_numbers(self, poses: dict, bad_rows: Mapping[int, str]) -> list[int]:
        files = {_frame_number(p) for p in (self.dir / "rgb").glob("*.png")} - {None}
        return sorted(files | set(poses) | set(bad_rows))

    def load(self, n: int, poses: dict, bad_rows: Mapping[int, str]) -> Optional[Frame]:
        cam, name = self.info.camera, f"{n:06d}.png"
        if n not in poses:
            if n in bad_rows:
                return self.skip(n, "bad pose row", bad_rows[n], self.dir / "poses.csv")
            return self.skip(n, "missing pose row", file=self.dir / "poses.csv")
        rgb_path, depth_path = self.dir / "rgb" / name, self.dir / "depth" / name
        bgr = None
        if self.load_rgb:   # the ground truth needs depth and labels only: the colour PNG is 2/3 of its reads
            bgr = cv2.imread(str(rgb_path), cv2.IMREAD_UNCHANGED) if rgb_path.is_file() else None
            bad = _check_rgb(bgr, cam)
            if bad:
                return self.skip(n, "bad rgb", bad, rgb_path)
        raw = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED) if depth_path.is_file() else None
        if raw is not None and (raw.ndim != 2 or raw.dtype != np.uint16):
            return self.skip(n, "bad depth", f"not 16-bit single-channel ({raw.dtype}, {raw.shape})", depth_path)
        depth = None if raw is None else (raw.astype(np.float32) * np.float32(self.info.depth_scale))
        bad = check_depth(depth, cam)
        if bad:
            return self.skip(n, "bad depth", bad, depth_path)
        labels, lab_path = None, self.dir / "labels" / name
        if self.load_labels and lab_path.parent.is_dir():   # a labelled stream: every frame needs its labels
            raw_l = cv2.imread(str(lab_path), cv2.IMREAD_UNCHANGED) if lab_path.is_file() else None
            if raw_l is None:
                return self.skip(n, "bad labels", "missing or unreadable", lab_path)
            labels = _decode_labels(raw_l)
            if labels is None or labels.shape != (cam.height, cam.width):
                return self.skip(n, "bad labels", "wrong size or type", lab_path)
            if self.info.classes and labels.max() >= len(self.info.classes):
                return self.skip(n, "bad labels", f"class id {labels.max()} out of range", lab_path)
        t, pose = poses[n]
        return Frame(rgb=None if bgr is None else np.ascontiguousarray(bgr[..., 2::-1]), depth=depth, pose=pose, camera=cam,
                     labels=labels, t=t, index=n, stream=self.stream)

    def __iter__(self) -> Iterator[Frame]:
        wi = get_worker_info()
        if wi is not None and wi.num_workers > 1:
            raise ValueError("StreamDataset is a time series: use num_workers <= 1")
        self.skipped = Counter()
        poses, bad_rows = read_poses(self.dir / self.pose_file)
        last_t = -np.inf
        for n in self.frame_numbers(poses, bad_rows):
            fr = self.load(n, poses, bad_rows)
            if fr is None:
                continue
            if not fr.t > last_t:
                self.skip(n, "time not increasing", f"t={fr.t} after {last_t}")
                continue
            last_t = fr.t
            yield fr


def iter_frames(root, stream: str, load_labels: bool = True, load_rgb: bool = True, true_poses: bool = False
                ) -> Iterator[Frame]:
    return iter(StreamDataset(root, stream, load_labels, load_rgb, true_poses))
