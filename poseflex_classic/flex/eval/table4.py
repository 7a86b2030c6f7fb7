"""``poseflex bench --only table4``: the flexible-arm paper's environmental columns, from images.

The paper's Table 4 scores its methods under bad lighting (bright and dark), occlusion (flushing
water and bubbles) and scope rotation (rotational motion blur), as the mean and median error
over all parameters. Here every condition is rendered (G3 poses, the default endoscope scene and,
unless ``quick``, random scenes from :func:`~poseflex_classic.flex.sim.random_scene.random_scene`)
and the methods see **colour images only**:

- ``skeleton`` gets ``FlexFrame(name, image=...)`` and segments the image itself (the one input
  check, ``observed_mask(segment=True)``, which calls ``segment_arm(image)`` without the scene);
- ``fit`` gets the mask of :func:`segment_image` with the scene (what ``poseflex segment``
  writes; given an image, its own input check segments with the scene too); ``track`` the same
  masks on a 30 fps sequence with no lost or occluded events of its own (the condition on every
  frame).

Beside them: the paper's SimPS and PoseEst figures on **its real data**, not ours (quoted for
scale only), the segmentation IoU per condition against the exact mask (the rotationally
blurred mask under blur; under water and bubbles the whole arm, which shows through them), and
how honest each method's rows are: of the rows it calls ``ok``, how many are off by more than
5 deg in some parameter (where the segmentation left the pose open, an honest row says
``poor-fit`` or ``uncertain``).
"""

from __future__ import annotations

import time

import numpy as np

__all__ = ["PAPER_TABLE4", "TABLE4_CONDITIONS", "run_table4", "table4_section"]

#: label, corruption, the paper's column it feeds
TABLE4_CONDITIONS = (
    ("clean", None, None),
    ("bright", "bright:0.5", "Lighting"),
    ("dark", "dark:0.5", "Lighting"),
    ("occlusion", "occlusion:0.5", "Occlusion"),
    ("blur", "blur:0.5", "Scope Rot."),
)

#: the paper's Table 4 on its real data: column -> method -> (mean, median) over all parameters, deg
PAPER_TABLE4 = {
    "Lighting": {"SimPS": (15.20, 11.55), "PoseEst": (10.49, 9.43)},
    "Occlusion": {"SimPS": (23.26, 12.51), "PoseEst": (18.68, 11.01)},
    "Scope Rot.": {"SimPS": (19.33, 10.16), "PoseEst": (12.67, 10.14)},
}


def _pooled(truth, pred) -> dict:
    """Mean and median of every parameter's absolute error pooled (deg), and the rows with a pose."""
    from .metrics import flex_errors_deg

    t = np.atleast_2d(np.asarray(truth, float))
    p = np.atleast_2d(np.asarray(pred, float))
    err = flex_errors_deg(t, p)
    has = np.all(np.isfinite(p), axis=1)
    e = err[has]
    e = e[np.isfinite(e)]
    return {
        "mean": float(np.mean(e)) if e.size else float("nan"),
        "median": float(np.median(e)) if e.size else float("nan"),
        "rows": int(has.sum()),
        "frames": len(t),
    }


def _honesty(truth, pred, statuses, tol_deg: float = 5.0) -> tuple[int, int]:
    """Rows with status ``ok`` and a pose, and how many of them are off by more than ``tol_deg``
    in some parameter."""
    from .metrics import flex_errors_deg

    t = np.atleast_2d(np.asarray(truth, float))
    p = np.atleast_2d(np.asarray(pred, float))
    ok = np.array([st == "ok" for st in statuses], bool) & np.all(np.isfinite(p), axis=1)
    if not ok.any():
        return 0, 0
    err = flex_errors_deg(t[ok], p[ok])
    return int(ok.sum()), int(np.sum(np.any(err > tol_deg, axis=1)))


def _scenes(quick: bool, scene_seed: int, n_random: int | None):
    from ..model.scene import default_scene
    from ..sim.random_scene import random_scene

    out = [("default", default_scene())]
    k = (0 if quick else 2) if n_random is None else n_random
    out += [(f"random {scene_seed + i}", random_scene(scene_seed + i)) for i in range(k)]
    return out


def run_table4(
    *, n: int = 10, seed: int = 0, quick: bool = False, progress: bool = False, scenes=None, track: bool = True
):
    """Errors and IoUs per scene, condition and method.

    Returns
    -------
    dict
        ``{"errors": {condition: {method: (truth list, pred list)}}, "status": {condition:
        {method: [row status, ...]}}, "iou": {condition: {"scene": [...], "image-only": [...]}},
        "ms": {"segment": [...]}, "scenes": [names]}``, pooled over the scenes.
    """
    from tqdm import tqdm

    from ...estimators import FlexFrame, make_flex
    from ..segment import arm_entry, iou, segment_arm, segment_image
    from ..sim.sequence import plan_sequence, simulate_sequence
    from ..sim.simulate import simulate_frames

    scenes = scenes if scenes is not None else _scenes(quick, 2000, None)
    errors: dict = {c: {} for c, _, _ in TABLE4_CONDITIONS}
    status: dict = {c: {} for c, _, _ in TABLE4_CONDITIONS}
    ious: dict = {c: {"scene": [], "image-only": []} for c, _, _ in TABLE4_CONDITIONS}
    seg_ms: list = []
    bar = tqdm(
        total=len(scenes) * len(TABLE4_CONDITIONS), desc="table4", unit="cond", disable=not progress, leave=False
    )
    for si, (_, scene) in enumerate(scenes):
        entry = arm_entry(scene)
        ests = {m: make_flex(m, scene) for m in ("skeleton", "fit")}
        tracker = make_flex("track", scene) if track else None
        for k, (label, corrupt, _) in enumerate(TABLE4_CONDITIONS):
            frames = list(simulate_frames(scene, group="G3", n=n, seed=seed + 100 * si + k, corrupt=corrupt))
            truth = [f.pose.as_array() for f in frames]
            masks = []
            for f in frames:
                exact = f.mask if label == "blur" else f.clean_mask
                t0 = time.process_time()
                seg = segment_image(f.image, scene, entry=entry).mask
                seg_ms.append(1000.0 * (time.process_time() - t0))
                masks.append(seg)
                ious[label]["scene"].append(iou(seg, exact))
                ious[label]["image-only"].append(iou(segment_arm(f.image), exact))
            runs = {
                "skeleton (image)": [ests["skeleton"].safe_estimate(FlexFrame(f.name, image=f.image)) for f in frames],
                "fit (seg. mask)": [
                    ests["fit"].safe_estimate(FlexFrame(f.name, mask=m)) for f, m in zip(frames, masks, strict=True)
                ],
            }
            for m, res in runs.items():
                errors[label].setdefault(m, ([], []))
                errors[label][m][0].extend(truth)
                errors[label][m][1].extend(_pred(r, len(truth[0])) for r in res)
                status[label].setdefault(m, []).extend(r.status for r in res)
            if tracker is not None:
                plan = plan_sequence(
                    2 * n, scene.arm.n_segments, seed=seed + 100 * si + k, lost=0.0, partial=0.0, blur=0.0
                )
                seq = list(simulate_sequence(scene, plan, seed=seed + 100 * si + k, corrupt=corrupt))
                seq_in = [FlexFrame(f.name, mask=segment_image(f.image, scene, entry=entry).mask) for f in seq]
                res = list(tracker.estimate_sequence(seq_in))
                errors[label].setdefault("track (seg. mask)", ([], []))
                errors[label]["track (seg. mask)"][0].extend(f.pose.as_array() for f in seq)
                errors[label]["track (seg. mask)"][1].extend(_pred(r, len(truth[0])) for r in res)
                status[label].setdefault("track (seg. mask)", []).extend(r.status for r in res)
            bar.update()
    bar.close()
    return {
        "errors": errors,
        "status": status,
        "iou": ious,
        "ms": {"segment": seg_ms},
        "scenes": [s for s, _ in scenes],
    }


def _pred(result, d: int):
    return result.pose.as_array() if result.pose is not None else [float("nan")] * d


def _fmt(x: float) -> str:
    return f"{x:6.2f}" if np.isfinite(x) else "     -"


def table4_section(
    *, n=None, seed: int = 0, quick: bool = False, progress: bool = True, track: bool | None = None
) -> str:
    """Text of the Table-4 bench: errors from images per condition, the paper's columns, IoUs."""
    import cv2

    from .bench import machine_line

    n = n or (4 if quick else 10)
    track = (not quick) if track is None else track
    t0 = time.process_time()
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # CPU time then counts no idle spinning of OpenCV's pool
    try:
        out = run_table4(n=n, seed=seed, quick=quick, progress=progress, track=track)
        lines = [machine_line()]
    finally:
        cv2.setNumThreads(threads)
    errs, ious = out["errors"], out["iou"]
    methods = list(next(iter(errs.values())))
    lines = [
        f"== Table 4 (environment) from images: G3, {n} frames per condition and scene"
        f"{f' (track: {2 * n}-frame sequences)' if track else ''}; scenes: {', '.join(out['scenes'])}; seed {seed} ==",
        *lines,
        "each cell: mean / median over all parameters (deg), rows with a pose / frames",
        "condition".ljust(12) + "".join(m.rjust(30) for m in methods),
    ]
    pooled = {}
    for label, _, _ in TABLE4_CONDITIONS:
        cells = []
        for m in methods:
            tr, pr = errs[label][m]
            s = _pooled(tr, pr)
            pooled[(label, m)] = (tr, pr)
            cells.append(f"{_fmt(s['mean'])} / {_fmt(s['median'])}  {s['rows']:3d}/{s['frames']:3d}")
        lines.append(label.ljust(12) + "".join(c.rjust(30) for c in cells))
    lines += [
        "",
        "the paper's columns (ours pooled over their conditions; the paper's SimPS and PoseEst on ITS REAL data):",
    ]
    lines.append(
        "column".ljust(12)
        + "".join(m.rjust(22) for m in methods)
        + "SimPS (paper)".rjust(18)
        + "PoseEst (paper)".rjust(18)
    )
    for col, paper in PAPER_TABLE4.items():
        cells = []
        for m in methods:
            tr, pr = [], []
            for label, _, c in TABLE4_CONDITIONS:
                if c == col:
                    tr += pooled[(label, m)][0]
                    pr += pooled[(label, m)][1]
            s = _pooled(tr, pr)
            cells.append(f"{_fmt(s['mean'])} / {_fmt(s['median'])}")
        ref = [f"{a:.2f} / {b:.2f}" for a, b in (paper["SimPS"], paper["PoseEst"])]
        lines.append(col.ljust(12) + "".join(c.rjust(22) for c in cells) + ref[0].rjust(18) + ref[1].rjust(18))
    lines += [
        "",
        "rows called ok / of them off by more than 5 deg in some parameter (an honest row says poor-fit or uncertain):",
        "condition".ljust(12) + "".join(m.rjust(30) for m in methods),
    ]
    for label, _, _ in TABLE4_CONDITIONS:
        cells = []
        for m in methods:
            n_ok, n_off = _honesty(*errs[label][m], out["status"][label][m])
            cells.append(f"{n_ok:3d} / {n_off:3d}")
        lines.append(label.ljust(12) + "".join(c.rjust(30) for c in cells))
    lines += ["", "segmentation IoU against the exact mask (median / min over frames; all scenes):"]
    lines.append("condition".ljust(12) + "with the scene".rjust(22) + "image only (skeleton's)".rjust(26))
    for label, _, _ in TABLE4_CONDITIONS:
        a, b = np.asarray(ious[label]["scene"]), np.asarray(ious[label]["image-only"])
        lines.append(
            label.ljust(12)
            + f"{np.median(a):.3f} / {a.min():.3f}".rjust(22)
            + f"{np.median(b):.3f} / {b.min():.3f}".rjust(26)
        )
    ms = np.asarray(out["ms"]["segment"])
    lines.append(f"segmenter: {np.median(ms):.1f} ms per frame (median CPU time; images of the scenes' own sizes)")
    lines.append(f"[table4: {time.process_time() - t0:.0f} CPU s]")
    return "\n".join(lines)
