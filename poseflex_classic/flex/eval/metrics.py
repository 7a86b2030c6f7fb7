"""Pose-error metrics and paper-style tables (SPEC section 7).

Per parameter, on absolute errors in degrees after both sides are canonical: mean, median,
Acc5 and Acc10 (percentage of frames with error below 5 and 10 degrees), as in the
flexible-arm paper's Tables 1-3. The roll error is circular; where every true bend is zero the
roll is unobservable and left out (NaN). Failed frames count as failures in Acc5/Acc10 (their
denominator is every frame); mean and median are over the frames that have an estimate; the
failure count is reported beside them.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import numpy as np

from ..model.arm import PCCPose, canonical_array, wrap_angle

__all__ = ["ParamStats", "flex_errors_deg", "format_flex_table", "format_side_by_side", "summarize_flex"]

STRAIGHT_ATOL = 1e-6  # rad: bends below this count as zero for roll observability


def _display_names(n: int) -> list[str]:
    if n == 2:
        return ["alpha", "beta", "gamma", "delta"]
    return PCCPose.names(n)


def flex_errors_deg(truth, pred) -> np.ndarray:
    """Absolute per-parameter errors in degrees, shape ``(N, n + 2)``.

    Parameters
    ----------
    truth : (N, n + 2) array_like
    pred : (N, n + 2) array_like
        NaN rows for failed frames (their errors are NaN).

    Examples
    --------
    >>> t = [[0.5, 0.2, 0.1, 3.1]]
    >>> p = [[-0.5, -0.2, 0.1, 3.1 - np.pi]]   # the equivalent form of the same shape
    >>> flex_errors_deg(t, p).round(9).tolist()
    [[0.0, 0.0, 0.0, 0.0]]
    """
    t = np.atleast_2d(np.asarray(truth, dtype=float))
    p = np.atleast_2d(np.asarray(pred, dtype=float))
    if t.shape != p.shape:
        raise ValueError(f"truth and pred must have the same shape, got {t.shape} and {p.shape}")
    ok = np.all(np.isfinite(p), axis=1)
    tc = canonical_array(t, atol=STRAIGHT_ATOL)
    pc = np.full_like(p, np.nan)
    if ok.any():
        pc[ok] = canonical_array(p[ok], atol=STRAIGHT_ATOL)
    err = np.abs(pc - tc)
    err[:, -1] = np.abs(wrap_angle(pc[:, -1] - tc[:, -1]))
    straight = np.all(np.abs(t[:, :-2]) <= STRAIGHT_ATOL, axis=1)
    err[straight, -1] = np.nan
    err = np.degrees(err)
    err[~ok] = np.nan
    return err


@dataclass(frozen=True)
class ParamStats:
    """Statistics of one parameter's errors (degrees, percentages)."""

    name: str
    mean_deg: float
    median_deg: float
    acc5: float
    acc10: float
    frames: int
    failed: int


def summarize_flex(truth, pred) -> list[ParamStats]:
    """Mean, median, Acc5 and Acc10 per parameter (see the module docstring)."""
    t = np.atleast_2d(np.asarray(truth, dtype=float))
    p = np.atleast_2d(np.asarray(pred, dtype=float))
    err = flex_errors_deg(t, p)
    failed = ~np.all(np.isfinite(p), axis=1)
    straight = np.all(np.abs(t[:, :-2]) <= STRAIGHT_ATOL, axis=1)
    names = _display_names(t.shape[1] - 2)
    out = []
    for j, name in enumerate(names):
        counted = ~straight if j == t.shape[1] - 1 else np.ones(len(t), bool)
        e = err[counted & ~failed, j]
        total = int(counted.sum())
        mean = float(np.mean(e)) if e.size else float("nan")
        med = float(np.median(e)) if e.size else float("nan")
        a5 = 100.0 * np.sum(e < 5.0) / total if total else float("nan")
        a10 = 100.0 * np.sum(e < 10.0) / total if total else float("nan")
        out.append(ParamStats(name, mean, med, float(a5), float(a10), total, int((counted & failed).sum())))
    return out


def _cell(v: float, pct: bool = False) -> str:
    if not np.isfinite(v):
        return "-"
    return f"{v:.1f}" if pct else f"{v:.2f}"


def format_flex_table(stats: list[ParamStats], title: str = "") -> str:
    """A table laid out like the paper's Tables 1-3: one column per parameter."""
    names = [s.name for s in stats]
    w = max(10, *(len(n) + 2 for n in names))
    lines = []
    if title:
        lines.append(title)
    lines.append("metric".ljust(12) + "".join(n.rjust(w) for n in names))
    rows = [
        ("Mean (deg)", [_cell(s.mean_deg) for s in stats]),
        ("Median (deg)", [_cell(s.median_deg) for s in stats]),
        ("Acc5 (%)", [_cell(s.acc5, True) for s in stats]),
        ("Acc10 (%)", [_cell(s.acc10, True) for s in stats]),
    ]
    for label, cells in rows:
        lines.append(label.ljust(12) + "".join(c.rjust(w) for c in cells))
    n_failed = max((s.failed for s in stats), default=0)
    frames = max((s.frames for s in stats), default=0)
    lines.append(f"frames: {frames}, failed: {n_failed}")
    return "\n".join(lines)


def format_side_by_side(results: dict[str, list[ParamStats]], title: str = "", extra: dict | None = None) -> str:
    """One column per method, one row per parameter; ``extra`` adds rows such as ms/frame.

    Each cell reads ``mean median Acc5 Acc10`` (degrees, degrees, %, %).
    """
    methods = list(results)

    def cell(s: ParamStats) -> str:
        return f"{_cell(s.mean_deg):>6} {_cell(s.median_deg):>6} {_cell(s.acc5, True):>5} {_cell(s.acc10, True):>5}"

    w = 26
    lines = [title] if title else []
    lines.append("".ljust(10) + "".join(m.rjust(w) for m in methods))
    lines.append("".ljust(10) + "".join("mean    med  Acc5 Acc10".rjust(w) for _ in methods))
    if not methods:
        return "\n".join([*lines, "(no methods)"])
    for j, s0 in enumerate(results[methods[0]]):
        lines.append(s0.name.ljust(10) + "".join(cell(results[m][j]).rjust(w) for m in methods))
    failed = {m: f"{max(s.failed for s in results[m])} / {max(s.frames for s in results[m])}" for m in methods}
    for label, values in {"failed": failed, **(extra or {})}.items():
        lines.append(label.ljust(10) + "".join(str(values.get(m, "-")).rjust(w) for m in methods))
    return "\n".join(lines)


def stats_to_json(stats: list[ParamStats], **meta) -> str:
    """JSON with one object per parameter (NaN written as null)."""

    def clean(d):
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in d.items()}

    return json.dumps({**meta, "parameters": [clean(asdict(s)) for s in stats]}, indent=2)
