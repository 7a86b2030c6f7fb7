"""Marker estimators behind the registry: ``chain`` (the kinematic-chain fit) and ``per-marker``.

Both are built once per robot, ``Estimator(robot, **options)``, and called per frame,
``estimate(frame, q_prev=None) -> MarkerResult``, or per sequence, ``estimate_sequence(frames)``
(which starts each frame from the previous good one). A frame that cannot be solved returns a
failed result with a short reason (``no-markers``, ``only-base-markers``, ``duplicate-id 5``,
``image-size 640x480 != 1280x960``, ``unobserved q_3``, ``base-not-seen``); nothing raises.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import cv2
import numpy as np

from .chain import fit_chain
from .detect import (
    Detections,
    detect_markers,
    make_detector,
    refine_corners_edges,
    select_markers,
)
from .geometry import mean_rotation, rotation_angle
from .permarker import (
    base_pose_from_markers,
    base_pose_from_sequence,
    joint_angles_per_marker,
    marker_poses,
)
from .robot import Robot

__all__ = ["ChainEstimator", "MarkerFrame", "MarkerResult", "PerMarkerEstimator"]


@dataclass(frozen=True, eq=False)
class MarkerFrame:
    """One image of the serial arm: ``name`` (the file stem), ``image`` (H, W[, 3]) uint8, or
    ``error`` when it could not be loaded."""

    name: str
    image: np.ndarray | None = None
    error: str | None = None


@dataclass(frozen=True, eq=False)
class MarkerResult:
    """Joint angles ``q`` (n,) radians, end effector ``ee`` (3,) mm in the base frame, the
    one-sigma ``std`` of q where known, ``markers`` used, ``cost`` (RMS corner residual, px) and
    ``status`` (``ok`` or a reason)."""

    q: np.ndarray | None
    ee: np.ndarray | None = None
    status: str = "ok"
    markers: int = 0
    cost: float = float("nan")
    std: np.ndarray | None = None
    extras: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.q is not None and self.status == "ok"

    def __bool__(self) -> bool:
        return self.ok

    @classmethod
    def failed(cls, status: str, markers: int = 0, **extras) -> MarkerResult:
        return cls(None, None, status, markers, extras=extras)


class MarkerEstimator:
    """Shared detection and checks; subclasses implement :meth:`solve`.

    Parameters
    ----------
    robot : Robot
    refine : {'edges', 'subpix', 'none', 'contour', 'apriltag'}
        Corner refinement: OpenCV's methods, or ``edges`` (the default): ``subpix`` followed by
        :func:`~poseflex_classic.markers.detect.refine_corners_edges`, which removes the
        0.2-0.6 px inward bias OpenCV's corners show on small markers.
    ratio_min : float
        IPPE error ratio that settles a marker's planar ambiguity on its own.
    dup_tol_px : float
        RMS distance within which a copy of a duplicated id agrees with the fitted kinematics.
    good_rms_px, max_rms_px : float
        Chain fit: above ``good_rms_px`` a grid of starts is tried; above ``max_rms_px`` the frame
        fails (``poor-fit``) rather than report a wrong pose.
    static_base : bool
        In :meth:`estimate_sequence`, fit one ``T_cam_base`` to the base markers of all frames
        (a fixed camera) rather than one per frame, where the robot does not give it.
    """

    name = "base"

    def __init__(
        self,
        robot: Robot,
        *,
        refine: str = "edges",
        ratio_min: float = 3.0,
        dup_tol_px: float = 3.0,
        static_base: bool = True,
        good_rms_px: float = 0.8,
        max_rms_px: float = 2.5,
    ):
        self.robot = robot
        self.refine = refine
        self.detector = make_detector(
            robot.dictionary, refine="subpix" if refine == "edges" else refine
        )
        self._cells = self.detector.getDictionary().markerSize + 2
        self.ratio_min = float(ratio_min)
        self.dup_tol_px = float(dup_tol_px)
        self.static_base = bool(static_base)
        self.sequence_T_cam_base = None
        self._home = (robot.q_min + robot.q_max) / 2  # the middle of the joint ranges
        self.good_rms_px = float(good_rms_px)
        self.max_rms_px = float(max_rms_px)

    def detect(self, image) -> Detections:
        """Detect and select the robot's markers (unknown ids dropped, duplicates set apart)."""
        det = select_markers(detect_markers(image, self.detector), self.robot.marker_ids)
        if self.refine == "edges" and len(det):
            C = det.corners
            for _ in range(2):
                C = refine_corners_edges(image, C, self.robot.camera, cells=self._cells)
            det = Detections(det.ids, C, det.duplicates)
        return det

    def observe(self, frame: MarkerFrame) -> Detections | MarkerResult:
        """Detections of a frame, or the failed result that ends it (bad image, no markers)."""
        if frame.error:
            return MarkerResult.failed(frame.error)
        image = frame.image
        if image is None:
            return MarkerResult.failed("no-image")
        image = np.asarray(image)
        if image.dtype != np.uint8:
            return MarkerResult.failed(f"image-dtype {image.dtype}")
        h, w = image.shape[:2]
        cam = self.robot.camera
        if (w, h) != cam.size:
            return MarkerResult.failed(f"image-size {w}x{h} != {cam.width}x{cam.height}")
        det = self.detect(image)
        if len(det) == 0 and not det.duplicates:
            return MarkerResult.failed("no-markers")
        links = {self.robot.marker(int(i)).link for i in det.ids}
        links |= {self.robot.marker(i).link for i in det.duplicates}
        if links == {0}:
            return MarkerResult.failed("only-base-markers", markers=len(det))
        return det

    def estimate(self, frame: MarkerFrame, q_prev=None, T_cam_base=None) -> MarkerResult:
        """Estimate one frame; ``T_cam_base`` overrides the robot's (e.g. a sequence's estimate)."""
        det = self.observe(frame)
        if isinstance(det, MarkerResult):
            return det
        return self.solve(det, q_prev, T_cam_base)

    def solve(self, det: Detections, q_prev, T_cam_base=None) -> MarkerResult:  # pragma: no cover
        raise NotImplementedError

    def safe_estimate(self, frame: MarkerFrame, q_prev=None, T_cam_base=None) -> MarkerResult:
        return self._safe(self.estimate, frame, q_prev, T_cam_base)

    @staticmethod
    def _safe(fn, *args) -> MarkerResult:
        try:
            return fn(*args)
        except (ValueError, ArithmeticError, RuntimeError, np.linalg.LinAlgError, cv2.error) as exc:
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            return MarkerResult.failed(f"error: {reason}"[:80])

    def estimate_sequence(self, frames: Iterable[MarkerFrame]) -> Iterator[MarkerResult]:
        """Per-frame estimates, each started from the previous good frame.

        With ``static_base`` (the default) and no ``T_cam_base`` in the robot, the camera is taken
        to be fixed: all frames are detected first and ``T_cam_base`` is fitted once to the base
        markers of every frame (:func:`base_pose_from_sequence`), then each frame is solved.
        """
        q_prev = None
        if self.robot.T_cam_base is None and self.static_base:
            obs = [self._safe(self.observe, f) for f in frames]
            T = self.sequence_base([o for o in obs if isinstance(o, Detections)])
            self.sequence_T_cam_base = T
            for o in obs:
                if isinstance(o, MarkerResult):
                    yield o
                    continue
                res = self._safe(self.solve, o, q_prev, T)
                if res.ok:
                    q_prev = res.q
                yield res
            return
        for frame in frames:
            res = self.safe_estimate(frame, q_prev)
            if res.ok:
                q_prev = res.q
            yield res

    def sequence_base(self, detections: list[Detections]):
        """One ``T_cam_base`` for a sequence seen by a fixed camera (None if never seen)."""
        return base_pose_from_sequence(self.robot, detections)

    # shared pieces ---------------------------------------------------------
    def _base_pose(self, observed: dict, T_cam_base=None, poses=None):
        """``(T_cam_base, known)``: given, the robot's, or measured in this frame."""
        if T_cam_base is not None:
            return np.asarray(T_cam_base, float), True
        if self.robot.T_cam_base is not None:
            return self.robot.T_cam_base, True
        return base_pose_from_markers(self.robot, observed, poses), False

    def _unobserved(self, ids) -> list[int]:
        top = max((self.robot.marker(i).link for i in ids), default=0)
        return list(range(top + 1, self.robot.n_joints + 1))


class PerMarkerEstimator(MarkerEstimator):
    """The paper's method: joint angles from relative rotations between marker frames."""

    name = "per-marker"

    def solve(self, det: Detections, q_prev, T_cam_base=None) -> MarkerResult:
        if det.duplicates:
            return MarkerResult.failed(
                "duplicate-id " + ",".join(map(str, sorted(det.duplicates))), len(det)
            )
        observed = det.as_dict()
        poses = marker_poses(self.robot, observed)
        T_cam_base, _ = self._base_pose(observed, T_cam_base, poses)
        if T_cam_base is None:
            return MarkerResult.failed("base-not-seen", len(det))
        q, _ = joint_angles_per_marker(self.robot, poses, T_cam_base, ratio_min=self.ratio_min)
        if np.any(np.isnan(q)):
            missing = ",".join(f"q_{j + 1}" for j in np.nonzero(np.isnan(q))[0])
            return MarkerResult.failed(f"unobserved {missing}", len(det))
        return MarkerResult(
            q, self.robot.ee_position(q), "ok", len(det), extras={"T_cam_base": T_cam_base}
        )


class ChainEstimator(MarkerEstimator):
    """Levenberg-Marquardt over every visible corner through FK(q) and ``T_cam_base``."""

    name = "chain"

    def _fit(self, observed: dict, q_prev, T_known, T0):
        poses = marker_poses(self.robot, observed)
        starts = []
        q_pm, _ = joint_angles_per_marker(
            self.robot, poses, T0 if T_known is None else T_known, ratio_min=self.ratio_min
        )
        fill = self._home if q_prev is None else np.asarray(q_prev, float)
        if not np.all(np.isnan(q_pm)):
            starts.append(np.where(np.isnan(q_pm), fill, q_pm))
        if q_prev is not None:
            starts.append(np.asarray(q_prev, float))
        starts.append(self._home)
        best = None
        for q0 in starts:
            fit = fit_chain(self.robot, observed, q0, T_cam_base=T_known, T_cam_base0=T0)
            if best is None or fit.rms_px < best.rms_px:
                best = fit
            if best.rms_px <= self.good_rms_px / 2:
                break
        if best.rms_px > self.good_rms_px:  # a poor minimum: try a coarse grid of starts
            lo, hi = self.robot.q_min, self.robot.q_max
            axes = [
                np.linspace(a + (b - a) / 6, b - (b - a) / 6, 3)
                for a, b in zip(lo, hi, strict=True)
            ]
            for q0 in np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, lo.size):
                fit = fit_chain(self.robot, observed, q0, T_cam_base=T_known, T_cam_base0=T0)
                if fit.rms_px < best.rms_px:
                    best = fit
                if best.rms_px < self.good_rms_px:
                    break
        return best

    def sequence_base(self, detections: list[Detections]):
        """The robust mean of the per-frame base poses of free-base chain fits.

        Two small coplanar base markers fix the base's tilt poorly on their own (degrees); each
        frame's chain fit also constrains it through every arm marker, and the mean over frames
        (after dropping frames more than 3 median deviations away) averages the noise down.
        Falls back to the base markers alone where no frame fits.
        """
        Ts, q_prev = [], None
        for det in detections:
            res = self._safe(self.solve, det, q_prev, None)
            if res.ok:
                Ts.append(res.extras["T_cam_base"])
                q_prev = res.q
        if not Ts:
            return base_pose_from_sequence(self.robot, detections)
        Ts = np.array(Ts)
        keep = np.ones(len(Ts), bool)
        for _ in range(2):
            R = mean_rotation(Ts[keep, :3, :3])
            t = np.median(Ts[keep, :3, 3], axis=0)
            dev = rotation_angle(np.einsum("ji,kjl->kil", R, Ts[:, :3, :3]))
            dev = dev + np.linalg.norm(Ts[:, :3, 3] - t, axis=1) / 100.0
            keep = dev <= 3 * np.median(dev[keep]) + 1e-12
        T = np.eye(4)
        T[:3, :3] = mean_rotation(Ts[keep, :3, :3])
        T[:3, 3] = Ts[keep, :3, 3].mean(axis=0)
        return T

    def solve(self, det: Detections, q_prev, T_cam_base=None) -> MarkerResult:
        robot = self.robot
        observed = det.as_dict()
        T_known, T0 = None, None
        T, known = self._base_pose(observed, T_cam_base)
        if T is None:
            return MarkerResult.failed("base-not-seen", len(det))
        if known:
            T_known = T
        else:
            T0 = T
        arm = [i for i in observed if robot.marker(i).link > 0]
        missing = self._unobserved(arm)
        if missing and det.duplicates:
            return MarkerResult.failed(
                "duplicate-id " + ",".join(map(str, sorted(det.duplicates))), len(det)
            )
        if missing:
            return MarkerResult.failed(
                "unobserved " + ",".join(f"q_{j}" for j in missing), len(det)
            )
        fit = self._fit(observed, q_prev, T_known, T0)
        if det.duplicates:  # keep the copy that agrees with the kinematics, if any
            from .geometry import project

            added = False
            for i, copies in det.duplicates.items():
                m = robot.marker(i)
                L = robot.fkine_links(fit.q)
                P = (fit.T_cam_base @ L[m.link])[:3] @ np.c_[m.corners, np.ones(4)].T
                uv = project(robot.camera.K, robot.camera.dist, P.T)
                errs = [np.sqrt(np.mean(np.sum((c - uv) ** 2, axis=1))) for c in copies]
                k = int(np.argmin(errs))
                if errs[k] < self.dup_tol_px:
                    observed[i] = copies[k]
                    added = True
            if added:
                fit = self._fit(
                    observed, fit.q, T_known, fit.T_cam_base if T_known is None else None
                )
        n_used = len(fit.ids)
        if fit.rms_px > self.max_rms_px:
            return MarkerResult.failed(f"poor-fit rms {fit.rms_px:.1f} px", n_used)
        std = np.sqrt(np.clip(np.diag(fit.cov_q), 0, None))
        return MarkerResult(
            fit.q,
            robot.ee_position(fit.q),
            "ok",
            n_used,
            fit.rms_px,
            std,
            extras={"T_cam_base": fit.T_cam_base, "cov_q": fit.cov_q, "iterations": fit.iterations},
        )
