"""The flexible-arm benchmark on random scenes (``poseflex bench --scenes K``).

Scene ``k`` of a run is :func:`~poseflex_classic.flex.sim.random_scene.random_scene` of seed
``scene_seed + k``; its frames are the simulator's G3 group, clean masks, data seed ``seed + k``:
the poses and masks that ``poseflex simulate flex --random-scene <scene seed> --seed <data seed>``
writes (:func:`g3_masks`; only the masks are rendered, the colour images cost 20 times more).
Every registered per-frame method is built once per scene (the set-up time is reported) and runs
on every frame; temporal methods (``temporal = True``, the tracker) run on a 30 fps sequence of
``3 n`` frames of the same scene (with its lost, occluded and blurred frames), unless
``sequences=False`` (the tracker costs about 50 ms a frame and 10 s of set-up a scene).

Per scene, and pooled over the scenes with the same number of segments (their parameters
differ), the tables give the paper's mean, median, Acc5 and Acc10 per parameter on every row
that carries a pose (SPEC section 5: ``uncertain`` and ``poor-fit`` rows carry one, failures
count as misses), then:

- ``determined``: the share of frames whose mask determines each parameter
  (:func:`~poseflex_classic.flex.eval.observability.determined_parameters`: a move of 5 degrees
  either way, within the joint limits, changes the mask beyond the renderer's noise), and each method's
  Acc5 on those frames only;
- rows with a pose, rows ``ok``, and the overconfident rows: frames with an error above 10
  degrees whose row says ``ok`` with every such parameter's sigma below a third of its error.

Seeds used to choose defaults should not be the seeds reported: the tuning runs of issue 17
use the default base 1000, reports another base (for example ``--scene-seed 9000``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ...estimators import available, get_flex, make_flex
from ..sim.random_scene import random_scene
from ..sim.render import render_mask
from ..sim.sequence import simulate_sequence
from ..sim.simulate import sample_poses
from .metrics import flex_errors_deg, format_side_by_side, summarize_flex
from .observability import determined_parameters
from .pipeline import frames_from_arrays, run_estimator

__all__ = ["SCENE_SEED", "MethodRun", "SceneRun", "describe_scene", "g3_masks", "run_scene", "scenes_section"]

SCENE_SEED = 1000  # default base seed of the random scenes
GROSS_DEG = 10.0


@dataclass
class MethodRun:
    """One method on one scene's frames: poses (NaN rows without one), sigmas, statuses, timing."""

    pred: np.ndarray  # (N, d) rad
    std: np.ndarray  # (N, d) rad, NaN where not given
    status: list
    ms_per_frame: float
    setup_s: float


@dataclass
class SceneRun:
    """A scene's truth, which parameters each frame's mask determines, and every method's run."""

    seed: int
    scene: object
    truth: np.ndarray  # (N, d)
    determined: np.ndarray  # (N, d) bool
    methods: dict = field(default_factory=dict)  # name -> MethodRun (per-frame data)
    sequence: dict = field(default_factory=dict)  # name -> (truth (T, d), MethodRun) for temporal methods


def _collect(results, d: int, ms: float, setup_s: float) -> MethodRun:
    pred = np.full((len(results), d), np.nan)
    std = np.full((len(results), d), np.nan)
    for i, r in enumerate(results):
        if r.pose is not None:
            pred[i] = r.pose.as_array()
            if r.std is not None:
                std[i] = np.asarray(r.std, dtype=float)
    return MethodRun(pred, std, [r.status for r in results], ms, setup_s)


def g3_masks(scene, n: int, seed: int):
    """The poses ``(n, d)`` and clean masks of ``simulate_frames(scene, group="G3", n=n, seed=seed)``,
    without its colour images (the same pose draw; ``tests/flex/test_scenes_bench.py`` checks it)."""
    pose_seed = np.random.SeedSequence(seed).spawn(1)[0]
    poses = sample_poses("G3", n, scene.arm.n_segments, np.random.default_rng(pose_seed))
    return poses, [render_mask(scene, q) for q in poses]


def describe_scene(scene) -> str:
    """One line: the arm, the camera and lens, the root's distance and tilt."""
    a, c = scene.arm, scene.camera
    seg = "/".join(f"{x:.1f}" for x in a.segment_lengths)
    R, t = scene.T_cam_robot[:3, :3], scene.T_cam_robot[:3, 3]
    tilt = np.degrees(np.arccos(np.clip(R[2, 0], -1.0, 1.0)))  # root tangent +x_r against +z_c
    return (
        f"arm {a.proximal_length:.1f}+[{seg}]+{a.tip_length:.1f} mm r {a.radius:.2f}; "
        f"{c.width}x{c.height} f {c.fx:.0f} px k1 {c.dist[0]:+.3f} k2 {c.dist[1]:+.3f}; "
        f"root {np.linalg.norm(t):.1f} mm away, tilt {tilt:.1f} deg"
    )


def run_scene(
    scene_seed: int,
    *,
    n: int = 30,
    seed: int = 0,
    methods=None,
    sequences: bool = True,
    progress: bool = False,
    n_segments: int | None = None,
) -> SceneRun:
    """Run methods on one random scene (see the module docstring)."""
    scene = random_scene(scene_seed, n_segments=n_segments, name=f"random-scene-{scene_seed}")
    methods = list(methods) if methods is not None else available("flex")
    truth, masks = g3_masks(scene, n, seed)
    run = SceneRun(scene_seed, scene, truth, determined_parameters(scene, truth))
    inputs = frames_from_arrays([f"{i:05d}" for i in range(n)], masks)
    seq = None
    for m in methods:
        t0 = time.perf_counter()
        est = make_flex(m, scene)
        setup = time.perf_counter() - t0
        if getattr(est, "temporal", False):
            if not sequences:
                continue
            if seq is None:
                seq = list(simulate_sequence(scene, T=3 * n, seed=seed))
            s_in = frames_from_arrays([f.name for f in seq], [f.mask for f in seq])
            res, dt = run_estimator(est, s_in, progress=progress, desc=f"scene {scene_seed} {m}")
            s_truth = np.array([f.pose.as_array() for f in seq])
            run.sequence[m] = (s_truth, _collect(res, truth.shape[1], 1000 * dt, setup))
            continue
        res, dt = run_estimator(est, inputs, progress=progress, desc=f"scene {scene_seed} {m}")
        run.methods[m] = _collect(res, truth.shape[1], 1000 * dt, setup)
    return run


def _overconfident(truth, r: MethodRun) -> tuple[int, int]:
    """(overconfident rows, rows with an error above GROSS_DEG); see the module docstring."""
    err = flex_errors_deg(truth, r.pred)
    has = np.all(np.isfinite(r.pred), axis=1)
    gross = has & np.any(np.nan_to_num(err) > GROSS_DEG, axis=1)
    std = np.degrees(np.nan_to_num(r.std, nan=0.0, posinf=np.inf))
    bad = 0
    for i in np.nonzero(gross)[0]:
        big = np.nan_to_num(err[i]) > GROSS_DEG
        if r.status[i] == "ok" and np.all(std[i, big] < err[i, big] / 3.0):
            bad += 1
    return bad, int(gross.sum())


def _tables(title: str, truth, determined, runs: dict) -> list[str]:
    lines = [""]
    if not runs:
        return [*lines, f"{title}: no method ran"]
    stats = {m: summarize_flex(truth, r.pred) for m, r in runs.items()}
    n = len(truth)
    extra = {
        "ms/frame": {m: f"{r.ms_per_frame:.1f}" for m, r in runs.items()},
        "set-up s": {m: f"{r.setup_s:.2f}" for m, r in runs.items()},
        "with pose": {m: f"{100 * np.mean(np.all(np.isfinite(r.pred), axis=1)):.1f} %" for m, r in runs.items()},
        "ok": {m: f"{100 * np.mean([s == 'ok' for s in r.status]):.1f} %" for m, r in runs.items()},
        "overconf.": {m: "{} of {} > 10 deg".format(*_overconfident(truth, r)) for m, r in runs.items()},
    }
    lines.append(format_side_by_side(stats, title=title, extra=extra))
    if determined is None:
        return lines
    names = [st.name for st in next(iter(stats.values()))]
    w = 10
    lines.append("determined by the mask (+-5 deg changes it beyond render noise), and Acc5 (%) on those frames")
    lines.append("".ljust(14) + "".join(nm.rjust(w) for nm in names))
    lines.append(
        "determined".ljust(14) + "".join(f"{100 * determined[:, j].mean():.1f}".rjust(w) for j in range(len(names)))
    )
    for m, r in runs.items():
        err = flex_errors_deg(truth, r.pred)
        cells = []
        for j in range(len(names)):
            d = determined[:, j]
            cells.append(f"{100 * np.mean(err[d, j] < 5.0):.1f}" if d.any() else "-")
        lines.append(f"Acc5 {m}".ljust(14) + "".join(c.rjust(w) for c in cells))
    lines.append(f"frames: {n}")
    return lines


def _pool(runs: list[SceneRun], key: str):
    """Pooled truth, determined flags and per-method runs over scenes (same number of segments)."""
    if key == "frames":
        truth = np.concatenate([r.truth for r in runs])
        det = np.concatenate([r.determined for r in runs])
        per = [r.methods for r in runs]
    else:
        truth = np.concatenate([r.sequence[m][0] for r in runs for m in list(r.sequence)[:1]])
        det = None
        per = [{m: v[1] for m, v in r.sequence.items()} for r in runs]
    names = [m for m in per[0] if all(m in p for p in per)]
    pooled = {}
    for m in names:
        rs = [p[m] for p in per]
        frames = np.array([len(x.status) for x in rs], float)
        pooled[m] = MethodRun(
            np.concatenate([x.pred for x in rs]),
            np.concatenate([x.std for x in rs]),
            [s for x in rs for s in x.status],
            float(np.average([x.ms_per_frame for x in rs], weights=frames)),
            float(np.mean([x.setup_s for x in rs])),
        )
    return truth, det, pooled


def scenes_section(
    *,
    scenes: int,
    scene_seed: int = SCENE_SEED,
    n=None,
    seed: int = 0,
    quick: bool = False,
    progress: bool = True,
    methods=None,
    sequences: bool = True,
) -> str:
    """Text of the random-scene benchmark: per-scene tables, then pooled ones."""
    if scenes < 1:
        raise ValueError(f"scenes must be >= 1, got {scenes}")
    n = n or (8 if quick else 30)
    methods = list(methods) if methods is not None else available("flex")
    seeds = [scene_seed + k for k in range(scenes)]
    lines = [
        f"== Flexible arm on {scenes} random scenes (scene seeds {seeds[0]}-{seeds[-1]}), {n} G3 frames each, "
        f"clean masks, data seeds {seed}-{seed + scenes - 1} =="
    ]
    if not sequences and any(getattr(get_flex(m), "temporal", False) for m in methods):
        lines.append("(temporal methods left out: sequences=False / --no-sequences)")
    runs = []
    for k, s in enumerate(seeds):
        r = run_scene(s, n=n, seed=seed + k, methods=methods, sequences=sequences, progress=progress)
        runs.append(r)
        lines += _tables(f"-- scene {s}: {describe_scene(r.scene)} --", r.truth, r.determined, r.methods)
        for m, (t, mr) in r.sequence.items():
            lines += _tables(f"-- scene {s}, {len(t)}-frame sequence --", t, None, {m: mr})
    for n_seg in sorted({r.scene.arm.n_segments for r in runs}):
        group = [r for r in runs if r.scene.arm.n_segments == n_seg]
        ids = " ".join(str(r.seed) for r in group)
        truth, det, pooled = _pool(group, "frames")
        lines += _tables(f"== pooled, {n_seg} segments: scenes {ids} ({len(truth)} frames) ==", truth, det, pooled)
        if all(r.sequence for r in group):
            truth, _, pooled = _pool(group, "sequence")
            lines += _tables(f"== pooled sequences, {n_seg} segments: scenes {ids} ==", truth, None, pooled)
    return "\n".join(lines)
