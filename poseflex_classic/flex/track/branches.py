"""Competing Kalman tracks on the branches a silhouette cannot tell apart (:class:`BranchTracker`).

Each hypothesis is a :class:`~poseflex_classic.flex.track.kalman.PoseTracker` with its history; the
bank scores them by their own measurements (:class:`Measurement`: the mask misfit, or the fit
cost) and keeps the cheapest. It knows nothing of how measurements are made (see
:mod:`~poseflex_classic.flex.track.estimator`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..base import FlexResult
from .kalman import PoseTracker, TrackStep, align_measurement

__all__ = ["BranchTracker", "Measurement"]


@dataclass(frozen=True, eq=False)
class Measurement:
    """What one fit says about a frame, for :class:`BranchTracker`.

    ``z`` (``(d,)``, any form) and ``R`` (``(d, d)``) are None when the fit is not usable as a
    measurement (``reason`` says why); ``cost`` is the fit's cost on this frame's mask (NaN when
    there was none): the costs of competing hypotheses on the same frame are comparable.
    ``misfit`` is the mask misfit of the pose (pixels where its rendered mask and the observed
    one disagree, per pixel of the arm's projected outline: a mean outline offset in px, the same
    on every scene), NaN when not computed; when finite it is the hypothesis's :attr:`score`.
    ``gate_scale`` multiplies the innovation gate's threshold for this measurement (a measurement
    that explains the mask well is let through a wider gate).
    """

    z: np.ndarray | None
    R: np.ndarray | None
    cost: float = float("nan")
    reason: str = "ok"
    result: FlexResult | None = None
    misfit: float = float("nan")
    gate_scale: float = 1.0

    @property
    def score(self) -> float:
        """What a hypothesis pays for this frame: the misfit where computed, else the fit cost.

        A measurement that is not usable (``z`` None) pays its misfit (of the hypothesis's own
        pose, where the caller computed it) or nothing known (NaN): never its fit cost, whose
        units differ from the misfit's.
        """
        if np.isfinite(self.misfit):
            return self.misfit
        return self.cost if self.z is not None else float("nan")


class _Hypothesis:
    """One branch: a :class:`PoseTracker` and its history (steps and fits since the sequence start)."""

    def __init__(self, tracker: PoseTracker, steps: list, fits: list, born: int) -> None:
        self.tracker = tracker
        self.steps = steps
        self.fits = fits
        self.score = 0.0
        self.last_cost = float("nan")  # the score of its last frame (see Measurement.score)
        self.born = born


class BranchTracker:
    """Competing :class:`PoseTracker` hypotheses on the branches a silhouette cannot tell apart.

    A silhouette often fits two poses nearly equally (the sign of a later bend, the roll mirrored
    about the view): a single track started on the wrong one stays there, since fits warm-started
    from it agree with it and the gate never fires. Here up to ``max_hypotheses`` tracks run side
    by side, each measured by its own warm-started fit; each accumulates the score of its frames
    (:attr:`Measurement.score`, clipped to ``score_band``; the same mask for all, so the scores
    compare), and after ``window`` scored frames only the cheapest survives (earlier, a track more
    than ``margin`` above the best is dropped, and tracks that converge onto each other are
    merged); on a tie the older one (the running track at a re-acquisition) wins. New hypotheses come from :meth:`start` (cold fit
    candidates at the start and at re-acquisition) and :meth:`spawn` (a periodic cold check).

    Parameters
    ----------
    n_segments : int
    max_hypotheses : int
    window : int
        Scored frames after which the bank is pruned to its best hypothesis.
    margin : float
        Accumulated-score lead after which a worse hypothesis is dropped before the window ends.
    score_band : (float, float)
        Each frame's score is clipped to this band: below its floor two poses explain the mask
        alike (its noise), above its cap neither does (a frame that tells nothing, an occluded
        one say). Within the band's floor the older hypothesis wins: a newcomer must explain the
        masks better, not as well, to take over. A frame without a known score pays the cap
        (with no cap: the worst score of the frame plus ``margin / 4``).
    merge_tol : float
        Hypotheses whose poses agree within this (rad, every parameter) are merged.
    **tracker_options
        Passed to every :class:`PoseTracker`.
    """

    def __init__(
        self,
        n_segments: int,
        *,
        max_hypotheses: int = 3,
        window: int = 8,
        margin: float = 150.0,
        score_band: tuple[float, float] = (0.0, np.inf),
        merge_tol: float = 0.05,
        **tracker_options,
    ) -> None:
        if max_hypotheses < 1:
            raise ValueError(f"max_hypotheses must be >= 1, got {max_hypotheses}")
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.n_segments = int(n_segments)
        self.max_hypotheses = int(max_hypotheses)
        self.window = int(window)
        self.margin = float(margin)
        lo, hi = (float(v) for v in score_band)
        if not lo <= hi:
            raise ValueError(f"score_band must be (floor, cap) with floor <= cap, got {score_band}")
        self.score_band = (lo, hi)
        self.merge_tol = float(merge_tol)
        self.tracker_options = tracker_options
        self.template = PoseTracker(n_segments, **tracker_options)
        self.reset()

    def reset(self) -> None:
        self.hyps: list[_Hypothesis] = []
        self.k = 0  # frames seen
        self.scored = 0  # frames scored since the last start / spawn
        self.pre_steps: list[TrackStep] = []  # frames before the first hypothesis
        self.pre_fits: list = []

    def skip(self, m: Measurement) -> TrackStep:
        """A frame before any hypothesis exists (no usable measurement yet)."""
        if self.hyps:
            raise RuntimeError("skip() is for frames before the first hypothesis; use step()")
        st = TrackStep(None, None, None, None, False, m.reason)
        self.pre_steps.append(st)
        self.pre_fits.append(m.result)
        self.k += 1
        return st

    def clipped(self, score: float) -> float:
        """A frame's score within :attr:`score_band` (NaN stays NaN)."""
        lo, hi = self.score_band
        return float(np.clip(score, lo, hi)) if np.isfinite(score) else float("nan")

    def _known(self, score: float) -> float:
        """A frame's clipped score, or what an unknown one pays (the cap; no cap: infinite)."""
        return score if np.isfinite(score) else self.score_band[1]

    # ------------------------------------------------------------------ queries

    @property
    def best(self) -> _Hypothesis | None:
        live = [h for h in self.hyps if h.tracker.initialised]
        return min(live, key=lambda h: h.score) if live else None

    @property
    def initialised(self) -> bool:
        return self.best is not None

    def predictions(self) -> list[np.ndarray]:
        """The predicted pose ``(d,)`` of every live hypothesis for the next frame."""
        d = self.template.d
        return [h.tracker.predict()[0][:d] for h in self.hyps if h.tracker.initialised]

    # ------------------------------------------------------------------ births

    def _new(self, m: Measurement, prefix: list, fprefix: list) -> _Hypothesis:
        h = _Hypothesis(PoseTracker(self.n_segments, **self.tracker_options), list(prefix), list(fprefix), self.k)
        h.tracker.step(m.z, m.R, reason=m.reason)
        x, P = h.tracker.x.copy(), h.tracker.P.copy()
        h.steps.append(TrackStep(x, P, x, P, True, "init"))
        h.fits.append(m.result)
        h.score = h.last_cost = self.clipped(m.score)
        return h

    def start(self, candidates: list[Measurement], warm: Measurement | None = None) -> TrackStep:
        """Begin afresh on the current frame from cold-fit ``candidates`` (best first).

        ``warm`` is the running best track's own measurement of this frame (at a re-acquisition):
        that track competes with the new ones; the others are dropped.
        """
        old = self.best
        bank = []
        if old is not None and warm is not None:
            self._advance(old, warm)
            bank.append(old)
        prefix = old.steps[: self.k] if old is not None else self.pre_steps
        fprefix = old.fits[: self.k] if old is not None else self.pre_fits
        for m in candidates:
            if len(bank) >= self.max_hypotheses:
                break
            if m.z is None or any(self._same(m.z, h) for h in bank):
                continue
            bank.append(self._new(m, prefix, fprefix))
        if not bank:  # nothing usable: advance what there is without a measurement
            m = candidates[0] if candidates else Measurement(None, None, reason="no-measurement")
            m = Measurement(None, None, m.cost, m.reason, m.result)
            return self.step([m] * len(self.hyps)) if self.hyps else self.skip(m)
        self.hyps = bank
        for h in bank:
            h.score = self._known(h.last_cost)
        self.scored = 1
        self.k += 1
        return self._prune()

    def spawn(self, m: Measurement) -> bool:
        """Add a hypothesis on the frame just stepped (a cold check's find); False when not added.

        Scores restart from this frame's costs, so the newcomer competes on equal terms.
        """
        if m.z is None or self.best is None or any(self._same(m.z, h) for h in self.hyps):
            return False
        if len(self.hyps) >= self.max_hypotheses:
            worst = max(self.hyps, key=lambda h: h.score)
            self.hyps.remove(worst)
        parent = self.best
        self.k -= 1
        h = self._new(m, parent.steps[: self.k], parent.fits[: self.k])
        self.k += 1
        self.hyps.append(h)
        for g in self.hyps:
            g.score = self._known(g.last_cost)
        self.scored = 1
        return True

    # ------------------------------------------------------------------ steps

    def _advance(self, h: _Hypothesis, m: Measurement) -> None:
        h.steps.append(h.tracker.step(m.z, m.R, reason=m.reason, gate_scale=m.gate_scale))
        h.fits.append(m.result)
        h.last_cost = self.clipped(m.score)

    def reinitialise(self, h: _Hypothesis, m: Measurement) -> TrackStep:
        """Restart ``h`` on ``m``, the frame just stepped (re-acquisition); the step says ``reinit``.

        The frame's step is replaced: its prior stays, its posterior is the new start.
        """
        if m.z is None or not h.steps:
            raise ValueError("reinitialise needs a usable measurement of a stepped hypothesis")
        d = self.template.d
        old = h.steps[-1]
        ref = old.x_prior[:d] if old.x_prior is not None else m.z
        za, _ = align_measurement(m.z, ref)
        h.tracker.initialise(za, m.R)
        h.tracker.misses = 0
        st = TrackStep(old.x_prior, old.P_prior, h.tracker.x.copy(), h.tracker.P.copy(), True, "reinit", old.d2)
        h.steps[-1] = st
        h.fits[-1] = m.result
        h.last_cost = self.clipped(m.score)
        return st

    def snapshot(self) -> tuple:
        """The bank's state, for :meth:`restore` (undo of a frame whose processing failed midway)."""
        hs = [
            (h, h.tracker.x, h.tracker.P, h.tracker.rejects, h.tracker.misses, h.score, h.last_cost, len(h.steps))
            for h in self.hyps
        ]
        return hs, self.k, self.scored, len(self.pre_steps)

    def restore(self, snap: tuple) -> None:
        """Back to a :meth:`snapshot` taken earlier in the same frame."""
        hs, self.k, self.scored, n_pre = snap
        del self.pre_steps[n_pre:], self.pre_fits[n_pre:]
        self.hyps = []
        for h, x, P, rejects, misses, score, last, n in hs:
            tr = h.tracker
            tr.x = None if x is None else x.copy()
            tr.P = None if P is None else P.copy()
            tr.rejects, tr.misses, h.score, h.last_cost = rejects, misses, score, last
            del h.steps[n:], h.fits[n:]
            self.hyps.append(h)

    def step(self, measurements: list[Measurement]) -> TrackStep:
        """Advance every hypothesis with its own measurement (one per entry of :attr:`hyps`)."""
        if len(measurements) != len(self.hyps):
            raise ValueError(f"need one measurement per hypothesis ({len(self.hyps)}), got {len(measurements)}")
        for h, m in zip(self.hyps, measurements, strict=True):
            self._advance(h, m)
        c = np.array([self.clipped(m.score) for m in measurements], dtype=float)
        if len(self.hyps) > 1 and np.any(np.isfinite(c)):
            hi = self.score_band[1]
            worst = hi if np.isfinite(hi) else np.nanmax(c) + self.margin / 4
            c = np.where(np.isfinite(c), c, worst)  # a failed fit scores worst
            for h, ci in zip(self.hyps, c, strict=True):
                h.score += float(ci)
            self.scored += 1
        self.k += 1
        return self._prune()

    def _same(self, z, h: _Hypothesis) -> bool:
        d = self.template.d
        za, _ = align_measurement(z, h.tracker.x[:d])
        return bool(np.all(np.abs(za - h.tracker.x[:d]) < self.merge_tol * 4))

    def _prune(self) -> TrackStep | None:
        d = self.template.d
        if len(self.hyps) > 1:
            best = self.best
            keep = [best]
            for h in sorted(self.hyps, key=lambda h: h.score):
                if h is best:
                    continue
                if h.score > best.score + self.margin or self.scored >= self.window:
                    continue
                za, _ = align_measurement(h.tracker.x[:d], best.tracker.x[:d])
                if np.all(np.abs(za - best.tracker.x[:d]) < self.merge_tol):
                    continue
                keep.append(h)
            self.hyps = keep
        b = self.best
        if b is None:
            return TrackStep(None, None, None, None, False, "no-track")
        return b.steps[-1]
