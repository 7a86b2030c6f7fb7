"""``poseflex bench --report DIR``: the comparison as a page a person looks at.

``DIR/index.html`` (plain HTML, PNG figures beside it, no script, no server, no network) holds:

- a rendered frame of the default scene and the estimates on its mask (the README's picture);
- the flexible arm on the default scene: the paper-style tables of every method and their error
  CDFs per condition and parameter (as the flexible-arm paper's Fig. 6);
- errors against observability: on G3 frames, each parameter's error where the mask determines
  it and where it does not (:func:`~poseflex_classic.flex.eval.observability.determined_parameters`);
- per-scene results on random scenes (``scenes`` of them);
- the paper's Table 4 layout, when that bench section is registered;
- a tracked sequence's timeline: truth, the per-frame fit and the track, lost and occluded
  frames shaded;
- the serial arm's tables (marker methods and the CNN+MLP baseline) and the CNN+MLP's per-joint
  errors beside the marker methods' and the paper's, with their CDF (``serial_arm.png``);
- a calibration of synthetic chessboard views: residuals, coverage and the projection
  uncertainty map.

Each part that fails is reported in its place with its reason; the page is written anyway.
``make figures`` copies the page's figures to ``docs/figures/`` (the README's pictures).
"""

from __future__ import annotations

import datetime as _dt
import html
import importlib
import time
import traceback
from pathlib import Path

import numpy as np

from ._version import __version__

__all__ = ["write_report"]


def _pyplot():
    """matplotlib's pyplot on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _frame(out: Path, seed: int) -> tuple[str, list[str]]:
    """The README picture: a rendered G3 frame of the default scene, its mask with the true and
    every per-frame method's backbone (``frame.png``)."""
    from .estimators import available, get_flex
    from .flex.eval.pipeline import frames_from_arrays
    from .flex.eval.plotting import plot_frame
    from .flex.model.scene import default_scene
    from .flex.sim.simulate import simulate_frames

    plt = _pyplot()
    scene = default_scene()
    f = next(iter(simulate_frames(scene, group="G3", n=1, seed=seed + 4)))
    frame = frames_from_arrays([f.name], [f.mask], [f.image])[0]
    poses, lines = {"truth": f.pose}, []
    for m in available("flex"):
        if get_flex(m).temporal:
            continue
        r = get_flex(m)(scene).estimate(frame)
        poses[m] = r.pose
        lines.append(f"{m}: {r.status}")
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.9))
    plot_frame(scene, f.image, {}, ax=axes[0], title="rendered endoscope frame (synthetic, exact)")
    plot_frame(scene, f.mask, poses, ax=axes[1], title="mask with true and estimated backbones")
    fig.tight_layout()
    fig.savefig(out / "frame.png", dpi=90)
    plt.close(fig)
    return f"default scene, one G3 frame (seed {seed + 4}); " + ", ".join(lines), ["frame.png"]


def _flex_default(out: Path, n: int, seed: int, progress: bool) -> tuple[str, list[str]]:
    from .flex.eval.bench import format_flex_bench, run_flex_bench
    from .flex.eval.plotting import plot_error_cdf

    setup, errors = {}, {}
    res = run_flex_bench(n=n, seed=seed, progress=progress, setup=setup, errors=errors)
    text = format_flex_bench(res, setup)
    figs = []
    plt = _pyplot()
    for label, per in errors.items():
        methods = [m for m in per if m != "truth"]
        d = per[methods[0]].shape[1]
        names = ["alpha", "beta", "gamma", "delta"] if d == 4 else [f"bend_{j + 1}" for j in range(d - 2)] + ["yaw", "roll"]
        fig, axes = plt.subplots(1, d, figsize=(3.2 * d, 2.8))
        for j, ax in enumerate(np.atleast_1d(axes)):
            plot_error_cdf({m: per[m][:, j] for m in methods}, ax=ax, title=f"{label}: {names[j]}")
        fig.tight_layout()
        name = f"cdf_{label.replace(' ', '_').replace('+', 'plus')}.png"
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        figs.append(name)
    return text, figs


def _observability(out: Path, n: int, seed: int) -> tuple[str, list[str]]:
    from .estimators import available, make_flex
    from .flex.base import FlexFrame
    from .flex.eval.metrics import flex_errors_deg
    from .flex.eval.observability import determined_parameters
    from .flex.model.scene import default_scene
    from .flex.sim.simulate import simulate_frames

    scene = default_scene()
    frames = list(simulate_frames(scene, group="G3", n=n, seed=seed + 100))
    truth = np.array([f.pose.as_array() for f in frames])
    det = determined_parameters(scene, truth)
    plt = _pyplot()
    from .estimators import get_flex

    methods = [m for m in available("flex") if not get_flex(m).temporal]
    fig, axes = plt.subplots(1, truth.shape[1], figsize=(3.2 * truth.shape[1], 2.8), sharey=True)
    lines = [f"G3, {n} frames of the default scene: share of frames whose mask determines each parameter"]
    lines.append("  " + "  ".join(f"{100 * det[:, j].mean():5.1f} %" for j in range(det.shape[1])))
    for mk, m in enumerate(methods):
        est = make_flex(m, scene)
        res = [est.estimate(FlexFrame(f.name, mask=f.mask)) for f in frames]
        pred = [r.pose.as_array() if r.has_pose else [np.nan] * truth.shape[1] for r in res]
        e = flex_errors_deg(truth, pred)
        for j, ax in enumerate(np.atleast_1d(axes)):
            for k, (sel, lab) in enumerate(((det[:, j], "determined"), (~det[:, j], "not determined"))):
                x = np.full(sel.sum(), mk * 3 + k)
                ax.plot(x + 0.1 * np.random.default_rng(0).standard_normal(x.size), np.nan_to_num(e[sel, j], nan=180.0), ".", ms=4,
                        label=f"{m}, {lab}" if j == 0 else None)
            ax.set_yscale("symlog", linthresh=1.0)
    for j, ax in enumerate(np.atleast_1d(axes)):
        ax.set_xticks([mk * 3 + k for mk in range(len(methods)) for k in (0, 1)],
                      [f"{m}\n{'det.' if k == 0 else 'not'}" for m in methods for k in (0, 1)], fontsize=7)
        ax.set_title(["alpha", "beta", "gamma", "delta"][j] if truth.shape[1] == 4 else f"param {j}", fontsize=9)
        ax.axhline(5.0, color="k", lw=0.6, ls="--")
    np.atleast_1d(axes)[0].set_ylabel("error (deg; no pose = 180)")
    fig.tight_layout()
    fig.savefig(out / "observability.png", dpi=90)
    plt.close(fig)
    return "\n".join(lines), ["observability.png"]


def _near(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``q`` or its equivalent (bends negated, roll + pi; SPEC section 3), whichever is nearer ``t``."""
    other = np.concatenate([-q[:-2], q[-2:-1], q[-1:] + np.pi])
    wrap = np.angle(np.exp(1j * (other[-1] - t[-1])))
    other[-1] = t[-1] + wrap
    q = q.copy()
    q[-1] = t[-1] + np.angle(np.exp(1j * (q[-1] - t[-1])))
    return q if np.sum((q - t) ** 2) <= np.sum((other - t) ** 2) else other


def _track_timeline(out: Path, n: int, seed: int) -> tuple[str, list[str]]:
    from .estimators import make_flex
    from .flex.base import FlexFrame
    from .flex.model.scene import default_scene
    from .flex.sim.sequence import plan_sequence, simulate_sequence

    scene = default_scene()
    T = 3 * n
    plan = plan_sequence(T, scene.arm.n_segments, seed=seed)
    frames = list(simulate_sequence(scene, T=T, seed=seed))
    inputs = [FlexFrame(f.name, mask=f.mask) for f in frames]
    truth = np.array([f.pose.as_array() for f in frames])
    track = list(make_flex("track", scene).estimate_sequence(inputs))
    fitres = list(make_flex("fit", scene).estimate_sequence(inputs))
    plt = _pyplot()
    d = truth.shape[1]
    fig, axes = plt.subplots(d, 1, figsize=(9, 1.8 * d), sharex=True)
    t = np.arange(T)
    def series(results):
        q = np.full_like(truth, np.nan)
        for i, r in enumerate(results):
            if r.has_pose:
                q[i] = _near(r.pose.as_array(), truth[i])
        return q

    q_fit, q_track = series(fitres), series(track)
    for j, ax in enumerate(axes):
        for i, ev in enumerate(plan.events):
            if str(ev) in ("lost", "occluded"):
                ax.axvspan(i - 0.5, i + 0.5, color="0.6" if ev == "lost" else "tab:orange", alpha=0.35, lw=0)
        ax.plot(t, np.degrees(truth[:, j]), "k-", lw=1.2, label="truth")
        if fitres:
            ax.plot(t, np.degrees(q_fit[:, j]), ".", ms=3, color="tab:blue", label="per-frame fit")
        ax.plot(t, np.degrees(q_track[:, j]), "-", lw=1, color="tab:red", label="track")
        ax.set_ylabel(["alpha", "beta", "gamma", "delta"][j] if d == 4 else f"q{j}", fontsize=8)
    axes[0].legend(fontsize=7, ncol=3, loc="upper right")
    axes[-1].set_xlabel("frame (30 fps); grey: lost, orange: partly occluded")
    fig.tight_layout()
    fig.savefig(out / "track_timeline.png", dpi=90)
    plt.close(fig)
    counts = {str(e): int(np.sum(plan.events == e)) for e in np.unique(plan.events)}
    return f"default scene, {T} frames at 30 fps; events: {counts}", ["track_timeline.png"]


def _calibration(out: Path, seed: int) -> tuple[str, list[str]]:
    import calib
    from calib._render import random_board_poses, render_board_view

    from .camera import Camera

    rng = np.random.default_rng(seed)
    K = np.array([[700.0, 0, 319.5], [0, 700.0, 239.5], [0, 0, 1]])
    cam = Camera(K=K, dist=np.array([-0.25, 0.08, 0.0, 0.0, 0.0]), width=640, height=480)
    board = calib.parse_board("chessboard:9x6:25")
    dets = []
    for k, T in enumerate(random_board_poses(cam, board, 12, rng=rng)):
        img = render_board_view(cam, board, T, rng=rng)
        dets.append(calib.detect_board(img, board, source=f"view{k:02d}"))
    cal = calib.calibrate(dets, board, rng=rng)
    paths = calib.plot_report(cal, out, prefix="calib")
    return calib.format_report(cal, next_view=False), [p.name for p in paths]


def _cnn(out: Path, seed: int, quick: bool, progress: bool, weights) -> tuple[str, list[str]]:
    from .cnn.bench import cnn_section, plot_protocol

    run: dict = {}
    text = cnn_section(seed=seed, quick=quick, progress=progress, weights=weights, keep=run)
    if not run:  # skipped (no torch, unreadable weights): the text says why
        return text, []
    _pyplot()
    plot_protocol(run, out / "serial_arm.png")
    return text, ["serial_arm.png"]


def _section_text(spec: str, **kw) -> str:
    module, _, attr = spec.partition(":")
    return getattr(importlib.import_module(module), attr)(**kw)


PARTS = ("frame", "flex", "observability", "scenes", "table4", "track", "markers", "cnn", "calib")


def write_report(
    out_dir,
    *,
    n: int | None = None,
    seed: int = 0,
    quick: bool = False,
    scenes: int = 3,
    progress: bool = True,
    parts=PARTS,
    weights=None,
) -> Path:
    """Run the benchmark parts and write ``out_dir/index.html`` with their tables and figures.

    Parameters
    ----------
    out_dir : str or Path
    n : int, optional
        Frames per condition (default 30, 6 with ``quick``).
    scenes : int
        Random scenes of the per-scene part (0 leaves it out).
    parts : sequence of str
        Which parts, of :data:`PARTS`.
    weights : path, optional
        The CNN+MLP weights of the ``cnn`` part (default: the shipped ones).

    Returns
    -------
    Path
        The page.
    """
    from .cli._bench import BENCH_SECTIONS

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        raise ValueError(f"unknown report part(s) {', '.join(unknown)} (known: {', '.join(PARTS)})")
    n = n or (6 if quick else 30)

    def text_of(section, **kw):
        return lambda: (_section_text(section, seed=seed, progress=progress, **kw), [])

    every = {
        "frame": ("A rendered frame and the estimates", lambda: _frame(out, seed)),
        "flex": ("Flexible arm, default scene", lambda: _flex_default(out, n, seed, progress)),
        "observability": ("Errors against observability", lambda: _observability(out, n, seed)),
        "scenes": ("Random scenes", text_of("poseflex_classic.flex.eval.scenes:scenes_section", n=max(3, n // 2), scenes=scenes)),
        "table4": ("The paper's Table 4 conditions", text_of(BENCH_SECTIONS.get("table4", ""), n=n, quick=quick)),
        "track": ("A tracked sequence", lambda: _track_timeline(out, n, seed)),
        "markers": ("Serial arm: marker methods", text_of(BENCH_SECTIONS["markers"], n=None, quick=quick)),
        "cnn": ("Serial arm: the CNN+MLP baseline beside them", lambda: _cnn(out, seed, quick, progress, weights)),
        "calib": ("Calibration of synthetic chessboard views", lambda: _calibration(out, seed)),
    }
    skip = {"scenes"} if scenes < 1 else set()
    skip |= {"table4"} if "table4" not in BENCH_SECTIONS else set()
    parts = [every[p] for p in PARTS if p in parts and p not in skip]
    body = []
    toc = []
    for k, (title, run) in enumerate(parts):
        t0 = time.perf_counter()
        try:
            text, figs = run()
            err = None
        except Exception as exc:  # one part's failure is shown in its place, not the page's end
            text, figs, err = "", [], f"{type(exc).__name__}: {exc}\n\n{traceback.format_exc(limit=4)}"
        dt = time.perf_counter() - t0
        anchor = f"s{k}"
        toc.append(f'<li><a href="#{anchor}">{html.escape(title)}</a></li>')
        body.append(f'<h2 id="{anchor}">{html.escape(title)}</h2>')
        if err:
            body.append(f'<p class="err">This part failed:</p><pre>{html.escape(err)}</pre>')
        for f in figs:
            body.append(f'<p><a href="{html.escape(f)}"><img src="{html.escape(f)}" alt="{html.escape(f)}"></a></p>')
        if text:
            body.append(f"<pre>{html.escape(text)}</pre>")
        body.append(f'<p class="note">{dt:.0f} s</p>')
    stamp = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>poseflex-classic benchmark report</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}}
pre{{background:#f6f6f6;padding:.6em;overflow-x:auto;font-size:12px}} img{{max-width:100%}}
.note{{color:#777;font-size:12px}} .err{{color:#b00}}</style></head><body>
<h1>poseflex-classic benchmark report</h1>
<p class="note">poseflex-classic {html.escape(__version__)}, {stamp}; {n} frames per condition, seed {seed}.
All flexible-arm figures are on the toolkit's own exact synthetic renders, not the papers' real data; the
papers' figures quoted in the tables are on their real data.</p>
<ul>{"".join(toc)}</ul>
{"".join(body)}
</body></html>
"""
    index = out / "index.html"
    index.write_text(page)
    return index
