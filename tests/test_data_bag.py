"""ROS bag import: write small bags the way robots record them with rosbags' own writers (ROS 2 MCAP and sqlite3,
ROS 1, split folders; raw and compressed colour, raw and compressedDepth depth; extrinsics on /tf_static),
import, and compare frames, camera poses, depth and skips; plus the bad bags."""
import struct
from dataclasses import dataclass

import cv2
import numpy as np
import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from data.bag_messages import decode_depth, decode_rgb, rigid
from data.bag_tf import BagTransformError, StaticTransforms, parse_body_to_camera
from data.dataset import StreamDataset
from data.import_bag import BagError, BagImportConfig, import_bag, main

W, H, N = 32, 24, 4
TOPICS = dict(rgb="/r1/front/color/compressed", depth="/r1/front/depth", pose="/r1/odometry",
              camera_info="/r1/front/color/info")
QA = 100 * 101.0            # compressedDepth's default quantisation: depth_quantization 100, depth_max 10 m
QB = 1.0 - QA / 10.0
# base_link → camera_link → camera_optical (the optical frame's usual rotation), on /tf_static in two messages
T_BL_CL = rigid((0.2, -0.05, 0.3), (0.0, 0.0871557, 0.0, 0.9961947))
T_CL_CO = rigid((0.0, 0.015, 0.0), (-0.5, 0.5, -0.5, 0.5))
CHAIN = [("base_link", "camera_link", T_BL_CL), ("camera_link", "camera_optical", T_CL_CO)]


@dataclass
class Spec:
    storage: str = "mcap"     # mcap | sqlite3 | ros1
    colour: str = "jpeg"      # jpeg | png | rgb8 | bgr8 | ... (any raw encoding)
    depth: str = "16UC1"      # 16UC1 | 32FC1 (raw) | cd16 | cd32 (compressedDepth) | any other raw encoding
    pose: str = "odom"        # odom | pose | posecov | tf
    chain: tuple = tuple(CHAIN)
    split: int = 1            # > 1: a folder of that many bags, /tf_static and CameraInfo in the first only
    depth_format: str = ""    # overrides the compressedDepth format string


def typestore(ros1: bool):
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:   # Noetic's store lacks tf2_msgs; a real ROS 1 bag carries the definition, as the writer stores it
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return ts


class Msgs:
    def __init__(self, ts, ros1: bool):
        self.T, self.ros1 = ts.types, ros1

    def header(self, t: float, frame: str):
        kw = dict(seq=0) if self.ros1 else {}
        stamp = self.T["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int(round((t % 1) * 1e9)))
        return self.T["std_msgs/msg/Header"](**kw, stamp=stamp, frame_id=frame)

    def info(self, t: float):
        T = self.T
        kw = dict(header=self.header(t, "camera_optical"), height=H, width=W, distortion_model="plumb_bob",
                  binning_x=0, binning_y=0, roi=T["sensor_msgs/msg/RegionOfInterest"](
                      x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
        k = np.array([30.0, 0, 15.5, 0, 31.0, 11.5, 0, 0, 1])
        names = ("D", "K", "R", "P") if self.ros1 else ("d", "k", "r", "p")
        kw.update(zip(names, [np.zeros(5), k, np.eye(3).ravel(), np.zeros(12)]))
        return T["sensor_msgs/msg/CameraInfo"](**kw)

    def raw_image(self, t: float, enc: str, a: np.ndarray):
        a = np.ascontiguousarray(a)
        h, w = a.shape[:2]
        return self.T["sensor_msgs/msg/Image"](header=self.header(t, "camera_optical"), height=h, width=w,
                                               encoding=enc, is_bigendian=0, step=a.nbytes // h,
                                               data=a.view(np.uint8).ravel())

    def compressed(self, t: float, fmt: str, data: bytes):
        return self.T["sensor_msgs/msg/CompressedImage"](header=self.header(t, "camera_optical"), format=fmt,
                                                         data=np.frombuffer(data, np.uint8))

    def transform(self, m: np.ndarray):
        T, q = self.T, quaternion_xyzw(m[:3, :3])
        return T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=m[0, 3], y=m[1, 3], z=m[2, 3]),
            rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))

    def tf_static(self, edges):
        T = self.T
        return T["tf2_msgs/msg/TFMessage"](transforms=[T["geometry_msgs/msg/TransformStamped"](
            header=self.header(0.0, "/" + p if self.ros1 else p), child_frame_id=c, transform=self.transform(m))
            for p, c, m in edges])

    def pose(self, t: float, kind: str, m: np.ndarray):
        T, q = self.T, quaternion_xyzw(m[:3, :3])
        P = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=m[0, 3], y=m[1, 3], z=m[2, 3]),
                                         orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
        h, cov = self.header(t, "odom"), np.zeros(36)
        if kind == "pose":
            return "geometry_msgs/msg/PoseStamped", T["geometry_msgs/msg/PoseStamped"](header=h, pose=P)
        if kind == "posecov":
            return "geometry_msgs/msg/PoseWithCovarianceStamped", T["geometry_msgs/msg/PoseWithCovarianceStamped"](
                header=h, pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=P, covariance=cov))
        if kind == "tf":
            return "geometry_msgs/msg/TransformStamped", T["geometry_msgs/msg/TransformStamped"](
                header=h, child_frame_id="base_link", transform=self.transform(m))
        V = T["geometry_msgs/msg/Vector3"](x=0, y=0, z=0)
        return "nav_msgs/msg/Odometry", T["nav_msgs/msg/Odometry"](
            header=h, child_frame_id="base_link", pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=P, covariance=cov),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](linear=V, angular=V),
                                                             covariance=cov))


def quaternion_xyzw(r: np.ndarray) -> np.ndarray:
    from data.geometry import rotation_to_quaternion
    w, x, y, z = rotation_to_quaternion(r)
    return np.array([x, y, z, w])


def colour_msg(m: Msgs, t: float, spec: Spec, rgb: np.ndarray):
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    if spec.colour == "jpeg":
        return "sensor_msgs/msg/CompressedImage", m.compressed(
            t, "rgb8; jpeg compressed bgr8", cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes())
    if spec.colour == "png":
        return "sensor_msgs/msg/CompressedImage", m.compressed(t, "png", cv2.imencode(".png", bgr)[1].tobytes())
    return "sensor_msgs/msg/Image", m.raw_image(t, spec.colour, bgr if spec.colour == "bgr8" else rgb)


def depth_msg(m: Msgs, t: float, spec: Spec, d: np.ndarray):
    """The message and the depth (m) the importer should read back."""
    mm = np.round(d * 1000).astype(np.uint16)
    if spec.depth in ("16UC1", "cd16"):
        if spec.depth == "16UC1":
            return "sensor_msgs/msg/Image", m.raw_image(t, "16UC1", mm), mm / 1000.0
        data = struct.pack("<iff", 0, 0.0, 0.0) + cv2.imencode(".png", mm)[1].tobytes()
        return ("sensor_msgs/msg/CompressedImage", m.compressed(t, spec.depth_format or "16UC1; compressedDepth png",
                                                                data), mm / 1000.0)
    if spec.depth == "cd32":
        inv = np.where(d > 0, np.round(QA / np.maximum(d, 1e-3) + QB), 0).astype(np.uint16)
        data = struct.pack("<iff", 0, QA, QB) + cv2.imencode(".png", inv)[1].tobytes()
        return ("sensor_msgs/msg/CompressedImage",
                m.compressed(t, spec.depth_format or "32FC1; compressedDepth", data), d)
    raw = np.where(d > 0, d, np.nan).astype(np.float32)
    return "sensor_msgs/msg/Image", m.raw_image(t, spec.depth, raw), d


def at(t: float, typed_msg: tuple) -> tuple:
    """(msgtype, msg) → (msgtype, t, msg)."""
    return typed_msg[0], t, typed_msg[1]


def make_msgs(ts, ros1: bool, spec: Spec):
    """(truth per frame: t, rgb, depth, T_world_body), [(topic, msgtype, t, msg)] sorted by time."""
    m, rng = Msgs(ts, ros1), np.random.default_rng(0)
    msgs = [(TOPICS["camera_info"], "sensor_msgs/msg/CameraInfo", 100.0, m.info(100.0))]
    for k, edge in enumerate(spec.chain):   # one TFMessage per edge, as robot_state_publisher + a driver do
        msgs.append(("/tf_static", "tf2_msgs/msg/TFMessage", 99.9 + 0.01 * k, m.tf_static([edge])))
    yy, xx = np.mgrid[0:H, 0:W]
    truth = []
    for i in range(N):
        t = 100.0 + i / 3
        rgb = np.stack([xx * 7 + 5 * i, yy * 9 + 3 * i, (xx + yy) * 3 + 40], -1).astype(np.uint8)
        d = rng.uniform(0.5, 6.0, (H, W))
        d[0, 0] = 0.0   # one pixel with no depth
        pose = rigid(rng.uniform(-5, 5, 3), rng.standard_normal(4))
        dtype, dmsg, d_back = depth_msg(m, t + 0.01, spec, d)
        truth.append((t, rgb, d_back, pose))
        msgs += [(TOPICS["rgb"], *at(t, colour_msg(m, t, spec, rgb))), (TOPICS["depth"], dtype, t + 0.01, dmsg),
                 (TOPICS["pose"], *at(t - 0.02, m.pose(t - 0.02, spec.pose, pose)))]
    # A last colour frame whose depth is far away in time: a counted 'no depth' skip.
    msgs.append((TOPICS["rgb"], *at(110.0, colour_msg(m, 110.0, spec, np.zeros((H, W, 3), np.uint8)))))
    return truth, sorted(msgs, key=lambda x: x[2])


def write_one(path, storage: str, ts, msgs, corrupt=()):
    """corrupt: (topic, k) pairs whose k-th message on that topic is written truncated (undecodable)."""
    if storage == "ros1":
        from rosbags.rosbag1 import Writer
        writer, ser = Writer(path), ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer, ser = Writer(path, version=9, storage_plugin=plugin), ts.serialize_cdr
    with writer:
        conns, seen = {}, {}
        for topic, mtype, t, msg in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, mtype, typestore=ts)
            raw = bytes(ser(msg, mtype))
            k = seen[topic] = seen.get(topic, -1) + 1
            writer.write(conns[topic], int(t * 1e9), raw[: len(raw) // 2] if (topic, k) in corrupt else raw)


def write_bag(tmp_path, spec: Spec, corrupt=()):
    """The bag's path (a file, a ROS 2 folder, or a folder of split parts) and the truth."""
    ros1 = spec.storage == "ros1"
    ts = typestore(ros1)
    truth, msgs = make_msgs(ts, ros1, spec)
    name = lambda stem: tmp_path / (stem + ".bag" if ros1 else stem)   # noqa: E731
    if spec.split == 1:
        write_one(name("b"), spec.storage, ts, msgs, corrupt)
        return name("b"), truth
    folder = tmp_path / "split"
    folder.mkdir()
    for part in range(spec.split):   # by time, the way a recorder splits: the latched topics in the first part
        chunk = [x for x in msgs if min(int((x[2] - 99.9) * spec.split / 1.2), spec.split - 1) == part]
        write_one(folder / (f"run_{part}.bag" if ros1 else f"run_{part}"), spec.storage, ts, chunk)
    return folder, truth


def check_frames(info, truth, spec: Spec, extrinsic: np.ndarray):
    cam = info.camera
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == (W, H, 30.0, 31.0, 15.5, 11.5)
    frames = list(StreamDataset(info.root, "r00"))
    assert len(frames) == len(truth)
    for fr, (t, rgb, depth, body) in zip(frames, truth):
        assert abs(fr.t - t) < 1e-6
        err = np.abs(fr.rgb.astype(int) - rgb)
        assert (err.mean() < 2 and err.max() < 24) if spec.colour == "jpeg" else not err.any()
        # compressedDepth 32FC1 quantises inverse depth: one step is d²/QA metres; the dataset stores millimetres
        tol = 0.0005 + 1e-6 + (depth ** 2 / QA / 2 if spec.depth == "cd32" else 0)
        assert (np.abs(fr.depth - depth) <= tol).all()
        assert fr.depth[0, 0] == 0
        assert np.allclose(fr.pose, body @ extrinsic, atol=1e-9)


@pytest.mark.parametrize("spec,body_frame", [
    (Spec("mcap", "jpeg", "16UC1", "odom"), ""),
    (Spec("sqlite3", "png", "cd16", "posecov"), "base_link"),   # PoseWithCovarianceStamped names no body frame
    (Spec("ros1", "bgr8", "cd32", "tf"), ""),
    (Spec("ros1", "png", "32FC1", "odom", split=3), ""),
    (Spec("mcap", "jpeg", "cd32", "odom", split=2), ""),
], ids=["mcap-jpeg-16UC1-odom", "sqlite3-png-cd16-posecov", "ros1-bgr8-cd32-tf", "ros1split-png-32FC1",
        "mcapsplit-jpeg-cd32"])
def test_round_trip(tmp_path, spec, body_frame):
    bag, truth = write_bag(tmp_path, spec)
    info, skipped = import_bag(bag, tmp_path / "ds", BagImportConfig(**TOPICS, body_frame=body_frame))
    assert skipped == {"no depth": 1}
    check_frames(info, truth, spec, T_BL_CL @ T_CL_CO)


def test_pose_is_the_camera_pose_without_static_transforms(tmp_path):
    """A PoseStamped bag without /tf_static imports as before static transforms were read: the pose is the camera's."""
    spec = Spec("sqlite3", "rgb8", "32FC1", "pose", chain=())
    bag, truth = write_bag(tmp_path, spec)
    info, skipped = import_bag(bag, tmp_path / "ds", BagImportConfig(**TOPICS))
    assert skipped == {"no depth": 1}
    check_frames(info, truth, spec, np.eye(4))


@pytest.mark.parametrize("enc", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8"])
def test_raw_colour_encodings(enc):
    m = Msgs(typestore(False), False)
    rgb = np.random.default_rng(1).integers(0, 256, (H, W, 3), dtype=np.uint8)
    if enc == "mono8":
        rgb = np.repeat(rgb[..., :1], 3, axis=2)
    a = {"rgb8": rgb, "bgr8": rgb[..., ::-1], "mono8": rgb[..., 0],
         "rgba8": np.dstack([rgb, np.full((H, W), 7, np.uint8)]),
         "bgra8": np.dstack([rgb[..., ::-1], np.full((H, W), 7, np.uint8)])}[enc]
    padded = np.zeros((H, a[0].nbytes + 3), np.uint8)   # rows padded beyond width × channels (`step`)
    padded[:, : a[0].nbytes] = np.ascontiguousarray(a).reshape(H, -1)
    msg = m.raw_image(0.0, enc, padded)
    msg.width = W
    assert np.array_equal(decode_rgb(msg, "sensor_msgs/msg/Image"), rgb)


def test_compressed_depth_without_header_and_plain_png():
    """The oldest compressedDepth recorders wrote the png alone; image_transport's png plugin writes 16UC1 pngs."""
    m = Msgs(typestore(False), False)
    mm = np.arange(H * W, dtype=np.uint16).reshape(H, W) + 500
    png = cv2.imencode(".png", mm)[1].tobytes()
    for fmt in ("16UC1; compressedDepth", "16UC1; png compressed mono16"):
        d = decode_depth(m.compressed(0.0, fmt, png), "sensor_msgs/msg/CompressedImage")
        assert np.allclose(d, mm / 1000.0, atol=1e-6)


def test_static_transform_tree_walks_up_and_down():
    """base_link is a child of base_footprint, the camera hangs off base_footprint: the lookup inverts one edge."""
    rng = np.random.default_rng(2)
    a, b, c = (rigid(rng.uniform(-1, 1, 3), rng.standard_normal(4)) for _ in range(3))
    tf = StaticTransforms()
    tf.add("base_footprint", "base_link", a)
    tf.add("base_footprint", "camera_link", b)
    tf.add("camera_link", "camera_optical", c)
    tf.add("map", "elsewhere", np.eye(4))
    assert np.allclose(tf.lookup("base_link", "camera_optical"), np.linalg.inv(a) @ b @ c)
    assert np.allclose(tf.lookup("camera_optical", "base_footprint"), np.linalg.inv(b @ c))
    assert tf.lookup("base_link", "elsewhere") is None
    tf.add("camera_optical", "base_footprint", np.eye(4))   # a malformed cycle ends the walk, not the program
    assert tf.lookup("base_link", "nowhere") is None


def test_parse_body_to_camera():
    assert np.allclose(parse_body_to_camera([1, 2, 3, 0, 0, 0, 1]), rigid((1, 2, 3), (0, 0, 0, 1)))
    m = T_BL_CL @ T_CL_CO
    assert np.allclose(parse_body_to_camera(m.ravel()), m)
    for bad in ([1, 2, 3], [2.0] * 16):
        with pytest.raises(ValueError, match="body-to-camera"):
            parse_body_to_camera(bad)


def cli_args(bag, out):
    return [str(bag), *(x for k, v in TOPICS.items() for x in (f"--{k.replace('_', '-')}", v)), "--out", str(out)]


def test_body_to_camera_flag_overrides_tf(tmp_path, capsys):
    bag, truth = write_bag(tmp_path, Spec("mcap", "png", "16UC1", "odom"))
    out = tmp_path / "ds"
    main(cli_args(bag, out) + ["--body-to-camera", "0.1", "-0.2", "0.3", "0", "0", "0.7071068", "0.7071068"])
    assert "4 frames; skipped {'no depth': 1}" in capsys.readouterr().out
    extr = rigid((0.1, -0.2, 0.3), (0, 0, 0.7071068, 0.7071068))
    frames = list(StreamDataset(out, "r00"))
    assert all(np.allclose(f.pose, body @ extr, atol=1e-6) for f, (_, _, _, body) in zip(frames, truth))
    with pytest.raises(SystemExit) as e:   # a wrong count: a usage error
        main(cli_args(bag, tmp_path / "ds2") + ["--body-to-camera", "1", "2", "3"])
    assert e.value.code == 2 and "7 numbers" in capsys.readouterr().err


def test_missing_transform_names_both_frames(tmp_path, capsys):
    bag, _ = write_bag(tmp_path, Spec("mcap", "jpeg", "16UC1", "odom", chain=(CHAIN[0],)))
    with pytest.raises(BagTransformError, match="'base_link' to camera frame 'camera_optical'"):
        import_bag(bag, tmp_path / "ds", BagImportConfig(**TOPICS))
    with pytest.raises(SystemExit) as e:
        main(cli_args(bag, tmp_path / "ds2"))
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.startswith("error: ") and "camera_optical" in err and "Traceback" not in err


def test_pose_without_body_frame_needs_one_when_tf_knows_the_camera(tmp_path):
    bag, truth = write_bag(tmp_path, Spec("mcap", "png", "16UC1", "pose"))
    with pytest.raises(BagTransformError, match="names no body frame.*--body-frame"):
        import_bag(bag, tmp_path / "ds", BagImportConfig(**TOPICS))


@pytest.mark.parametrize("spec,match", [
    (Spec("mcap", "yuv422", "16UC1"), r"rgb topic /r1/front/color/compressed: unsupported colour encoding 'yuv422'"),
    (Spec("sqlite3", "png", "cd16", depth_format="16UC1; compressedDepth rvl"),
     r"depth topic /r1/front/depth: unsupported depth compression format '16UC1; compressedDepth rvl'"),
    (Spec("ros1", "png", "8UC1"), r"depth topic /r1/front/depth: unsupported depth encoding '8UC1'"),
], ids=["yuv422", "rvl", "8UC1"])
def test_unknown_encoding_is_an_error(tmp_path, spec, match):
    bag, _ = write_bag(tmp_path, spec)
    with pytest.raises(BagError, match=match) as e:
        import_bag(bag, tmp_path / "ds", BagImportConfig(**TOPICS))
    assert str(bag) in str(e.value)


@pytest.mark.parametrize("storage,split", [("mcap", 1), ("sqlite3", 1), ("ros1", 1), ("ros1", 2)])
def test_truncated_file_is_an_error_naming_it(tmp_path, capsys, storage, split):
    bag, _ = write_bag(tmp_path, Spec(storage, "png", "16UC1", split=split))
    files = sorted(p for p in bag.rglob("*") if p.suffix in (".mcap", ".db3", ".bag")) if bag.is_dir() else [bag]
    victim = files[-1]
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    with pytest.raises(BagError, match="cannot read bag") as e:
        import_bag(bag, tmp_path / "ds", BagImportConfig(**TOPICS))
    assert str(victim if split > 1 else bag) in str(e.value)
    with pytest.raises(SystemExit) as e:
        main(cli_args(bag, tmp_path / "ds2"))
    assert e.value.code == 2 and "Traceback" not in capsys.readouterr().err


def test_undecodable_images_are_counted_skips(tmp_path):
    spec = Spec("mcap", "jpeg", "cd16")
    ts = typestore(False)
    truth, msgs = make_msgs(ts, False, spec)
    rgb_k = [i for i, x in enumerate(msgs) if x[0] == TOPICS["rgb"]][1]
    depth_k = [i for i, x in enumerate(msgs) if x[0] == TOPICS["depth"]][2]
    msgs[rgb_k][3].data = np.frombuffer(b"\xff\xd8 not a jpeg", np.uint8)
    msgs[depth_k][3].data = msgs[depth_k][3].data[:40]   # header + a cut png
    write_one(tmp_path / "b", "mcap", ts, msgs)
    info, skipped = import_bag(tmp_path / "b", tmp_path / "ds", BagImportConfig(**TOPICS))
    assert skipped == {"bad rgb": 1, "bad depth": 1, "no depth": 1}
    assert [round(f.t, 6) for f in StreamDataset(info.root, "r00")] == [round(truth[i][0], 6) for i in (0, 3)]


def test_missing_topic_lists_available(tmp_path):
    bag, _ = write_bag(tmp_path, Spec("mcap"))
    cfg = BagImportConfig(**{**TOPICS, "depth": "/nope"})
    with pytest.raises(BagError, match=r"depth=/nope(.|\n)*/r1/front/color/compressed  "
                                       r"\[sensor_msgs/msg/CompressedImage\]"):
        import_bag(bag, tmp_path / "ds", cfg)


@pytest.mark.parametrize("fail", ["missing topic", "write error"])
def test_reader_is_closed_on_every_path(tmp_path, monkeypatch, fail):
    import data.import_bag as ib
    bag, _ = write_bag(tmp_path, Spec("sqlite3"))
    closed = []
    real_open = ib.open_reader

    def spy_open(path):
        reader = real_open(path)
        real_close = reader.close
        reader.close = lambda: (closed.append(True), real_close())
        return reader
    monkeypatch.setattr(ib, "open_reader", spy_open)
    cfg = BagImportConfig(**{**TOPICS, "pose": "/nope"}) if fail == "missing topic" else BagImportConfig(**TOPICS)

    def failing_writer(*args, **kwargs):   # fails before it ever starts the frame generator
        raise ValueError("disk full")
    if fail == "write error":
        monkeypatch.setattr(ib, "write_dataset", failing_writer)
    with pytest.raises(ValueError, match="/nope|disk full"):
        import_bag(bag, tmp_path / "ds", cfg)
    assert closed == [True]


@pytest.mark.parametrize("storage", ["mcap", "ros1"])
def test_corrupt_messages_are_counted_skips(tmp_path, caplog, storage):
    spec = Spec(storage, "png", "32FC1")
    ts = typestore(storage == "ros1")
    truth, msgs = make_msgs(ts, storage == "ros1", spec)
    bag = tmp_path / ("b.bag" if storage == "ros1" else "b")
    write_one(bag, storage, ts, msgs, corrupt={(TOPICS["rgb"], 1), (TOPICS["pose"], 3)})
    info, skipped = import_bag(bag, tmp_path / "ds", BagImportConfig(**TOPICS))
    # RGB 1 is unreadable; RGB 3 loses its pose (the next one is 0.33 s away); the last RGB has no depth.
    assert skipped == {"bad message": 2, "no pose": 1, "no depth": 1}
    frames = list(StreamDataset(info.root, "r00"))
    assert [round(f.t, 6) for f in frames] == [round(truth[i][0], 6) for i in (0, 2)]
    assert np.array_equal(frames[1].rgb, truth[2][1])
    assert f"{TOPICS['rgb']} message at bag time 100.333 s skipped: bad message" in caplog.text
    assert f"{TOPICS['pose']} message at bag time 100.980 s skipped: bad message" in caplog.text


def test_refuses_existing_dataset(tmp_path):
    """Importing into an old labelled dataset would keep its stale label PNGs: refused, nothing touched."""
    bag, out = write_bag(tmp_path, Spec("mcap", "png"))[0], tmp_path / "ds"
    (out / "r00" / "labels").mkdir(parents=True)
    (out / "r00" / "labels" / "000000.png").write_bytes(b"old")
    with pytest.raises(ValueError, match="ds: already exists and is not empty"):
        import_bag(bag, out, BagImportConfig(**TOPICS))
    assert sorted(p.name for p in out.rglob("*")) == ["000000.png", "labels", "r00"]
    (tmp_path / "empty").mkdir()   # an empty folder is fine
    import_bag(bag, tmp_path / "empty", BagImportConfig(**TOPICS))


def test_main(tmp_path, capsys):
    bag, out = write_bag(tmp_path, Spec("mcap", "png", "16UC1", "tf"))[0], tmp_path / "ds"
    args = cli_args(bag, out) + ["--stream", "cam0"]
    main(args)
    assert "stream cam0, 4 frames; skipped {'no depth': 1}" in capsys.readouterr().out
    d = StreamDataset(out, "cam0")
    assert len(list(d)) == N and not d.skipped
    with pytest.raises(SystemExit) as e:   # a second run refuses
        main(args)
    assert e.value.code == 2 and "already exists" in capsys.readouterr().err
