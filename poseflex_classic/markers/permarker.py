"""The paper's per-marker method: joint angles from relative rotations between marker frames.

Each visible marker gives its link's frame, ``T_cam_link = T_cam_marker T_link_marker^-1`` (markers
on one link are averaged, rotations by their chordal mean). For joint i, the relative rotation of
link i to link i-1 is ``Rz(q_i + theta_offset_i) Rx(alpha_i)`` (standard DH), so
``q_i = atan2(R[1, 0], R[0, 0]) - theta_offset_i`` with ``R = R_{i-1}^T R_i Rx(alpha_i)^T``.
Only rotations are used, as in the paper; translations only serve the base pose.

The planar ambiguity of each marker is resolved by its IPPE error ratio where that is decisive
(>= ``ratio_min``), otherwise by kinematic consistency: the candidate whose relative rotation to
the parent link is closest to a pure rotation about the joint axis wins.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..camera import invert_transform
from .geometry import mean_rotation
from .pnp import MarkerPose, rt_to_transform, solve_marker_pose
from .robot import Robot

__all__ = [
    "base_pose_from_markers",
    "base_pose_from_sequence",
    "joint_angles_per_marker",
    "marker_poses",
]


def _rx(alpha: float) -> np.ndarray:
    c, s = np.cos(alpha), np.sin(alpha)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def marker_poses(robot: Robot, observed: dict) -> dict[int, MarkerPose]:
    """IPPE + LM pose of every observed marker (``observed``: id -> ``(4, 2)`` corners)."""
    return {
        i: solve_marker_pose(c, robot.marker(i).size, robot.camera, i) for i, c in observed.items()
    }


def base_pose_from_markers(robot: Robot, observed: dict, poses: dict | None = None):
    """``T_cam_base`` from the base markers seen (None when there is none).

    One marker: its best IPPE pose. Several: ``cv2.solvePnP`` (SQPnP) over all their corners in the
    base frame, refined with ``cv2.solvePnPRefineLM``.
    """
    base = [i for i in observed if robot.marker(i).link == 0]
    if not base:
        return None
    if len(base) == 1:
        i = base[0]
        pose = (poses or {}).get(i) or solve_marker_pose(
            observed[i], robot.marker(i).size, robot.camera, i
        )
        return pose.best @ invert_transform(robot.marker(i).T_link_marker)
    obj = np.concatenate([robot.marker(i).corners for i in base]).reshape(-1, 1, 3)
    img = np.concatenate([observed[i] for i in base]).reshape(-1, 1, 2).astype(float)
    ok, rv, tv = cv2.solvePnP(obj, img, robot.camera.K, robot.camera.dist, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        return None
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
    rv, tv = cv2.solvePnPRefineLM(
        obj, img, robot.camera.K, robot.camera.dist, rv, tv, criteria=crit
    )
    return rt_to_transform(rv, tv)


def base_pose_from_sequence(robot: Robot, detections) -> np.ndarray | None:
    """One ``T_cam_base`` for a fixed camera, from the base markers of many frames.

    Every frame's base corners are stacked as repeated observations of the same 3D points and
    solved by SQPnP + ``solvePnPRefineLM``; None when no frame shows a base marker.
    """
    obj, img = [], []
    for det in detections:
        for i, c in det.as_dict().items():
            if robot.marker(i).link == 0:
                obj.append(robot.marker(i).corners)
                img.append(np.asarray(c, float))
    if not obj:
        return None
    obj_a = np.concatenate(obj).reshape(-1, 1, 3)
    img_a = np.concatenate(img).reshape(-1, 1, 2)
    if len(obj) == 1:
        return base_pose_from_markers(
            robot,
            {i: c for d in detections for i, c in d.as_dict().items() if robot.marker(i).link == 0},
        )
    cam = robot.camera
    ok, rv, tv = cv2.solvePnP(obj_a, img_a, cam.K, cam.dist, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        return None
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    rv, tv = cv2.solvePnPRefineLM(obj_a, img_a, cam.K, cam.dist, rv, tv, criteria=crit)
    return rt_to_transform(rv, tv)


def joint_angles_per_marker(
    robot: Robot, poses: dict[int, MarkerPose], T_cam_base, *, ratio_min: float = 3.0
):
    """Joint angles from relative marker rotations.

    Parameters
    ----------
    robot : Robot
    poses : dict
        id -> :class:`MarkerPose` of the visible arm (and base) markers.
    T_cam_base : (4, 4) ndarray
    ratio_min : float
        IPPE error ratio above which the better solution is taken without further check.

    Returns
    -------
    q : (n,) ndarray
        NaN for joints whose link or parent link shows no marker.
    R_cam_link : dict
        link -> ``(3, 3)`` rotation used.
    """
    n = robot.n_joints
    R_cam_link: dict[int, np.ndarray] = {0: np.asarray(T_cam_base)[:3, :3]}
    by_link: dict[int, list[MarkerPose]] = {}
    for i, p in poses.items():
        link = robot.marker(i).link
        if link > 0:
            by_link.setdefault(link, []).append(p)
    q = np.full(n, np.nan)
    for link in range(1, n + 1):
        alpha, off = robot.dh[link - 1, 1], robot.dh[link - 1, 3]
        parent = R_cam_link.get(link - 1)
        Rs = []
        for p in by_link.get(link, []):
            R_lm = robot.marker(p.id).T_link_marker[:3, :3]
            cands = [T[:3, :3] @ R_lm.T for T in p.T_cam_marker]
            if p.ratio >= ratio_min or parent is None:
                Rs.append(cands[0])
                continue
            # kinematic consistency: parent^T R Rx(alpha)^T should be a rotation about z
            errs = [np.arccos(np.clip((parent.T @ R @ _rx(alpha).T)[2, 2], -1, 1)) for R in cands]
            Rs.append(cands[int(np.argmin(errs))])
        if not Rs:
            continue
        R = mean_rotation(Rs) if len(Rs) > 1 else Rs[0]
        R_cam_link[link] = R
        if parent is not None:
            Rrel = parent.T @ R @ _rx(alpha).T
            q[link - 1] = np.arctan2(Rrel[1, 0], Rrel[0, 0]) - off
    q = (q + np.pi) % (2 * np.pi) - np.pi
    return q, R_cam_link
