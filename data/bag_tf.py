"""The camera's fixed place on the vehicle: static transforms from /tf_static, or one given by hand.

Convention (tf's): a transform with header.frame_id P and child_frame_id C is T_P_C, the pose of C in P (it
maps C coordinates to P). The importer writes T_world_camera = T_world_body · T_body_camera, where
T_world_body is the pose topic's message and T_body_camera is composed along the static tree from the body
frame (the pose's child frame, e.g. base_link) to the camera frame (the colour image's header.frame_id, the
optical frame: z forward, x right, y down), up to their common ancestor and down again.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from data.bag_messages import BagError, frame_name, rigid, transform_matrix


class BagTransformError(BagError):
    """No static transform links the body frame to the camera frame."""


class StaticTransforms:
    """Static tf edges by child frame, {child: (parent, T_parent_child)}: in tf a frame has one parent, and a
    later message for the same child replaces the earlier one (as tf2's buffer does)."""

    def __init__(self) -> None:
        self.edges: dict[str, tuple[str, np.ndarray]] = {}

    def add_message(self, msg) -> None:
        """Every transform of a tf2_msgs/TFMessage."""
        for tr in msg.transforms:
            self.add(frame_name(tr.header.frame_id), frame_name(tr.child_frame_id), transform_matrix(tr.transform))

    def add(self, parent: str, child: str, t_parent_child: np.ndarray) -> None:
        self.edges[child] = (parent, np.asarray(t_parent_child, np.float64))

    def frames(self) -> set[str]:
        return set(self.edges) | {p for p, _ in self.edges.values()}

    def ancestors(self, frame: str) -> dict[str, np.ndarray]:
        """{frame and each ancestor, nearest first: T_ancestor_frame}; stops at a cycle (malformed tf)."""
        out, t = {frame: np.eye(4)}, np.eye(4)
        while frame in self.edges:
            parent, t_pc = self.edges[frame]
            if parent in out:
                break
            t, frame = t_pc @ t, parent
            out[frame] = t
        return out

    def lookup(self, target: str, source: str) -> Optional[np.ndarray]:
        """T_target_source through the nearest common ancestor, or None when the frames are not linked."""
        up_target = self.ancestors(target)
        for anc, t_anc_source in self.ancestors(source).items():
            if anc in up_target:
                return np.linalg.inv(up_target[anc]) @ t_anc_source
        return None


def body_to_camera(tf: StaticTransforms, body: str, camera: str, where: str) -> np.ndarray:
    """T_body_camera from the static transforms; `where` names the bag and tf topic in errors.

    A pose that names no body frame (PoseStamped) is taken as the camera pose itself, as before static
    transforms were read, unless the static tree knows the camera frame: then the extrinsic would be
    silently dropped, so the body frame must be given.
    """
    if not body:
        if camera in tf.frames():
            raise BagTransformError(f"{where}: the pose topic names no body frame, but the static transforms "
                                    f"place the camera frame {camera!r}: give --body-frame (e.g. base_link) or "
                                    "--body-to-camera")
        return np.eye(4)
    if body == camera:
        return np.eye(4)
    if not camera:
        raise BagTransformError(f"{where}: the colour images name no frame (empty header.frame_id), so the body "
                                f"frame {body!r} cannot be linked to them: give --camera-frame or --body-to-camera")
    t = tf.lookup(body, camera)
    if t is None:
        known = ", ".join(sorted(tf.frames())) or "none"
        raise BagTransformError(f"{where}: no static transform links body frame {body!r} to camera frame "
                                f"{camera!r} (static frames: {known}); give --body-to-camera X Y Z QX QY QZ QW, "
                                "or --body-frame / --camera-frame")
    return t


def parse_body_to_camera(values: Sequence[float]) -> np.ndarray:
    """T_body_camera from 7 numbers x y z qx qy qz qw (static_transform_publisher's order) or 16 (a row-major
    4×4 rigid transform); ValueError otherwise."""
    v = np.asarray(values, np.float64).ravel()
    if v.size == 7:
        return rigid(v[:3], v[3:])
    if v.size != 16:
        raise ValueError(f"--body-to-camera takes 7 numbers (x y z qx qy qz qw) or 16 (a 4x4), got {v.size}")
    m = v.reshape(4, 4)
    r = m[:3, :3]
    if not (np.isfinite(m).all() and np.allclose(m[3], [0, 0, 0, 1]) and np.allclose(r @ r.T, np.eye(3), atol=1e-6)
            and np.linalg.det(r) > 0):
        raise ValueError("--body-to-camera 4x4 is not a rigid transform (rotation, translation, last row 0 0 0 1)")
    return m
