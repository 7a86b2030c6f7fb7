"""``cnn``: the CNN+MLP baseline as a marker-method estimator (``estimate markers --method cnn``).

It shares the marker estimators' interface (``Estimator(robot, **options)``,
``estimate(frame)``, ``estimate_sequence(frames)`` yielding
:class:`~poseflex_classic.markers.MarkerResult`), so the CLI, the benchmark and the notebooks
treat it like ``chain`` and ``per-marker``. It uses no markers (``markers`` is 0 in the CSV); the
end effector is the robot's DH forward kinematics of the predicted joints. Torch is needed when
the estimator is built.

Without ``weights`` it loads the weights shipped in the package (:func:`shipped_weights`,
``poseflex_classic/cnn/weights/``, trained for the default robot and camera of ``simulate markers``
as ``weights/README.md`` records); a checkpoint is read with ``weights_only=True``, so a weights
file is data, never code.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np

from ..markers.estimator import MarkerFrame, MarkerResult

__all__ = ["SHIPPED_WEIGHTS", "CNNEstimator", "shipped_weights"]

#: File name of the shipped checkpoint inside ``poseflex_classic/cnn/weights/``.
SHIPPED_WEIGHTS = "cnn_mlp_default.pt"


def shipped_weights():
    """Path of the weights shipped with the package; ``ValueError`` if the install lacks them."""
    from importlib.resources import files

    path = files("poseflex_classic.cnn").joinpath("weights", SHIPPED_WEIGHTS)
    if not path.is_file():
        raise ValueError(f"weights: the shipped CNN weights are missing ({path}); give --weights FILE")
    return path


class CNNEstimator:
    """Joint angles from a trained :class:`~poseflex_classic.cnn.train.CNNModel`.

    Parameters
    ----------
    robot : Robot
        Gives the DH model for the end effector and the joint limits the angles are clipped to.
    weights : path or CNNModel, optional
        A checkpoint from ``poseflex train cnn`` (or a model in memory); default: the shipped
        weights (:func:`shipped_weights`).
    batch : int
        Frames per forward pass in :meth:`estimate_sequence`.
    **marker_options
        The marker methods' options (``refine``, ``static_base``, ...) are accepted and ignored.
    """

    name = "cnn"

    def __init__(self, robot, *, weights=None, batch: int = 32, **marker_options) -> None:
        from .train import CNNModel

        if weights is None:
            weights = shipped_weights()
        self.model = weights if isinstance(weights, CNNModel) else CNNModel.load(weights)
        self.robot = robot
        if self.model.n_joints != robot.n_joints:
            raise ValueError(f"weights: trained for {self.model.n_joints} joints, the robot has {robot.n_joints}")
        self.batch = int(batch)
        if self.batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")

    def _check(self, frame: MarkerFrame) -> MarkerResult | None:
        if frame.error:
            return MarkerResult.failed(frame.error)
        if frame.image is None:
            return MarkerResult.failed("no-image")
        image = np.asarray(frame.image)
        if image.dtype != np.uint8:
            return MarkerResult.failed(f"image-dtype {image.dtype}")
        h, w = image.shape[:2]
        W, H = self.model.config["image_size"]
        if (w, h) != (W, H):
            return MarkerResult.failed(f"image-size {w}x{h} != {W}x{H}")
        return None

    def _results(self, images) -> list[MarkerResult]:
        out = self.model.predict(images)
        q = np.clip(out["q"], self.robot.q_min, self.robot.q_max)
        ee = self.robot.ee_position(q)
        return [
            MarkerResult(
                q[k],
                ee[k],
                "ok",
                0,
                extras={"cls": out["cls"][k], "probs": [p[k] for p in out["probs"]]},
            )
            for k in range(len(q))
        ]

    def estimate(self, frame: MarkerFrame, q_prev=None, T_cam_base=None) -> MarkerResult:
        """One frame (``q_prev`` and ``T_cam_base`` are not used)."""
        bad = self._check(frame)
        return bad if bad is not None else self._results([frame.image])[0]

    def safe_estimate(self, frame: MarkerFrame, q_prev=None, T_cam_base=None) -> MarkerResult:
        try:
            return self.estimate(frame)
        except (ValueError, RuntimeError) as exc:
            return MarkerResult.failed(f"error: {str(exc).splitlines()[0]}"[:80])

    def estimate_sequence(self, frames: Iterable[MarkerFrame]) -> Iterator[MarkerResult]:
        """Per-frame estimates, run in batches; bad frames keep their place as failed results."""
        pending: list[tuple[int, np.ndarray]] = []
        done: dict[int, MarkerResult] = {}
        k_next = 0

        def flush():
            if pending:
                for (k, _), res in zip(pending, self._results([im for _, im in pending]), strict=True):
                    done[k] = res
                pending.clear()

        k = -1
        for k, frame in enumerate(frames):
            bad = self._check(frame)
            if bad is not None:
                done[k] = bad
            else:
                pending.append((k, frame.image))
            if len(pending) >= self.batch:
                flush()
            while k_next in done:
                yield done.pop(k_next)
                k_next += 1
        flush()
        while k_next <= k:
            yield done.pop(k_next)
            k_next += 1
