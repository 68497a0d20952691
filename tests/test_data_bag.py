"""ROS bag import round trip: write small ROS 2 and ROS 1 bags with rosbags' own writers, import, compare."""
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from data.dataset import StreamDataset, quaternion_to_rotation
from data.import_bag import BagImportConfig, import_bag, main

W, H, N = 16, 12, 4
TOPICS = dict(rgb="/cam/rgb", depth="/cam/depth", pose="/nav/odom", camera_info="/cam/info")


def make_msgs(ts, ros1: bool, depth_enc: str, pose_type: str):
    T = ts.types
    rng = np.random.default_rng(0)
    Time = T["builtin_interfaces/msg/Time"]

    def header(t):
        kw = dict(seq=0) if ros1 else {}
        return T["std_msgs/msg/Header"](**kw, stamp=Time(sec=int(t), nanosec=int(round((t % 1) * 1e9))),
                                         frame_id="cam")

    truth, msgs = [], []
    k = [20.0, 0, 7.5, 0, 21.0, 5.5, 0, 0, 1]
    info_kw = dict(header=header(100.0), height=H, width=W, distortion_model="plumb_bob",
                   binning_x=0, binning_y=0,
                   roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                              do_rectify=False))
    names = ("D", "K", "R", "P") if ros1 else ("d", "k", "r", "p")
    info_kw.update(dict(zip(names, [np.zeros(5), np.array(k), np.eye(3).ravel(), np.zeros(12)])))
    msgs.append((TOPICS["camera_info"], "sensor_msgs/msg/CameraInfo", 100.0, T["sensor_msgs/msg/CameraInfo"](**info_kw)))
    for i in range(N):
        t = 100.0 + i / 3
        rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        depth_m = rng.uniform(0.5, 6.0, (H, W)).astype(np.float32)
        if depth_enc == "16UC1":
            depth_m = np.round(depth_m * 1000) / 1000
            ddata, step = np.round(depth_m * 1000).astype("<u2").view(np.uint8).ravel(), W * 2
        else:
            depth_m[0, 0] = np.nan
            ddata, step = depth_m.astype("<f4").view(np.uint8).ravel(), W * 4
        enc, img = ("bgr8", rgb[..., ::-1]) if i % 2 else ("rgb8", rgb)
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        pos = rng.uniform(-5, 5, 3)
        truth.append((t, rgb, np.nan_to_num(depth_m, nan=0.0), q, pos))
        msgs.append((TOPICS["rgb"], "sensor_msgs/msg/Image", t, T["sensor_msgs/msg/Image"](
            header=header(t), height=H, width=W, encoding=enc, is_bigendian=0, step=W * 3,
            data=np.ascontiguousarray(img).ravel())))
        msgs.append((TOPICS["depth"], "sensor_msgs/msg/Image", t + 0.01, T["sensor_msgs/msg/Image"](
            header=header(t + 0.01), height=H, width=W, encoding=depth_enc, is_bigendian=0, step=step, data=ddata)))
        P = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=pos[0], y=pos[1], z=pos[2]),
                                         orientation=T["geometry_msgs/msg/Quaternion"](w=q[0], x=q[1], y=q[2], z=q[3]))
        if pose_type == "odom":
            cov = np.zeros(36)
            Tw = T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0, y=0, z=0),
                                               angular=T["geometry_msgs/msg/Vector3"](x=0, y=0, z=0))
            pm = T["nav_msgs/msg/Odometry"](header=header(t - 0.02), child_frame_id="base",
                                            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=P, covariance=cov),
                                            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=Tw, covariance=cov))
            msgs.append((TOPICS["pose"], "nav_msgs/msg/Odometry", t - 0.02, pm))
        else:
            msgs.append((TOPICS["pose"], "geometry_msgs/msg/PoseStamped", t - 0.02,
                         T["geometry_msgs/msg/PoseStamped"](header=header(t - 0.02), pose=P)))
    # A last RGB frame whose depth is far away in time: must be a counted skip.
    msgs.append((TOPICS["rgb"], "sensor_msgs/msg/Image", 110.0, T["sensor_msgs/msg/Image"](
        header=header(110.0), height=H, width=W, encoding="rgb8", is_bigendian=0, step=W * 3,
        data=np.zeros(H * W * 3, np.uint8))))
    return truth, sorted(msgs, key=lambda m: m[2])


def write_bag(path, ros1: bool, depth_enc: str, pose_type: str, corrupt=()):
    """corrupt: (topic, k) pairs whose k-th message on that topic is written truncated (undecodable)."""
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    truth, msgs = make_msgs(ts, ros1, depth_enc, pose_type)
    if ros1:
        from rosbags.rosbag1 import Writer
        writer, ser = Writer(path), ts.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer
        writer, ser = Writer(path, version=9), ts.serialize_cdr
    with writer:
        conns, seen = {}, {}
        for topic, mtype, t, msg in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, mtype, typestore=ts)
            raw = bytes(ser(msg, mtype))
            k = seen[topic] = seen.get(topic, -1) + 1
            writer.write(conns[topic], int(t * 1e9), raw[: len(raw) // 2] if (topic, k) in corrupt else raw)
    return truth


@pytest.mark.parametrize("ros1,depth_enc,pose_type", [(False, "16UC1", "odom"), (False, "32FC1", "pose"),
                                                      (True, "32FC1", "odom")])
def test_bag_round_trip(tmp_path, ros1, depth_enc, pose_type):
    bag = tmp_path / ("b.bag" if ros1 else "b2")
    truth = write_bag(bag, ros1, depth_enc, pose_type)
    info, skipped = import_bag(bag, tmp_path / "ds", BagImportConfig(**TOPICS))
    assert skipped == {"no depth": 1}
    cam = info.camera
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == (W, H, 20.0, 21.0, 7.5, 5.5)
    frames = list(StreamDataset(info.root, "r00"))
    assert len(frames) == N
    for fr, (t, rgb, depth, q, pos) in zip(frames, truth):
        assert abs(fr.t - t) < 1e-6
        assert np.array_equal(fr.rgb, rgb)
        assert np.abs(fr.depth - depth).max() <= 0.0005 + 1e-6
        assert np.allclose(fr.pose[:3, :3], quaternion_to_rotation(q), atol=1e-9)
        assert np.allclose(fr.pose[:3, 3], pos, atol=1e-9)


def test_missing_topic_lists_available(tmp_path):
    bag = tmp_path / "b2"
    write_bag(bag, False, "16UC1", "odom")
    cfg = BagImportConfig(**{**TOPICS, "depth": "/nope"})
    with pytest.raises(ValueError, match=r"depth=/nope(.|\n)*/cam/rgb  \[sensor_msgs/msg/Image\]"):
        import_bag(bag, tmp_path / "ds", cfg)


@pytest.mark.parametrize("fail", ["missing topic", "write error"])
def test_reader_is_closed_on_every_path(tmp_path, monkeypatch, fail):
    import data.import_bag as ib
    bag = tmp_path / "b2"
    write_bag(bag, False, "16UC1", "odom")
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


@pytest.mark.parametrize("ros1", [False, True])
def test_corrupt_messages_are_counted_skips(tmp_path, caplog, ros1):
    bag = tmp_path / ("b.bag" if ros1 else "b2")
    truth = write_bag(bag, ros1, "32FC1", "odom", corrupt={(TOPICS["rgb"], 1), (TOPICS["pose"], 3)})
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
    bag, out = tmp_path / "b2", tmp_path / "ds"
    write_bag(bag, False, "16UC1", "odom")
    (out / "r00" / "labels").mkdir(parents=True)
    (out / "r00" / "labels" / "000000.png").write_bytes(b"old")
    with pytest.raises(ValueError, match="ds: already exists and is not empty"):
        import_bag(bag, out, BagImportConfig(**TOPICS))
    assert sorted(p.name for p in out.rglob("*")) == ["000000.png", "labels", "r00"]
    (tmp_path / "empty").mkdir()   # an empty folder is fine
    import_bag(bag, tmp_path / "empty", BagImportConfig(**TOPICS))


def test_main(tmp_path, capsys):
    bag, out = tmp_path / "b2", tmp_path / "ds"
    write_bag(bag, False, "16UC1", "pose")
    args = [str(bag), "--rgb", TOPICS["rgb"], "--depth", TOPICS["depth"], "--pose", TOPICS["pose"],
            "--camera-info", TOPICS["camera_info"], "--out", str(out), "--stream", "cam0"]
    main(args)
    assert "stream cam0, 4 frames; skipped {'no depth': 1}" in capsys.readouterr().out
    d = StreamDataset(out, "cam0")
    assert len(list(d)) == N and not d.skipped
    with pytest.raises(SystemExit, match="error: .*already exists"):   # a second run refuses
        main(args)
