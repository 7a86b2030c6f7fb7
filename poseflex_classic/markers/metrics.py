"""Joint-angle and end-effector metrics, as the serial-arm paper's Tables 5-6 (SPEC section 7).

Per joint, on wrapped errors in degrees over the frames that succeeded: MSE, MAE, R^2, plus the
median and Acc5/Acc10 (the share of *all* frames with error below 5 / 10 degrees, failures
counting as misses). End effector: mean and standard deviation of the position error, mm.
Failed frames are counted and reported, never dropped silently.
"""

from __future__ import annotations

import numpy as np

__all__ = ["PAPER_TABLES", "format_table", "joint_metrics"]

#: What the serial-arm paper reports (issue 7): per-joint MAE (deg) and end-effector mean (mm).
PAPER_TABLES = {
    "ArUco-PnP (paper)": {"mae_deg": (2.42, 3.22, 5.22), "ee_mean_mm": "5.3-12.3"},
    "CNN+MLP (paper)": {"mae_deg": (0.75, 0.69, 1.69), "ee_mean_mm": "2.5-5.6"},
}


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def joint_metrics(q_true, q_pred, ee_true=None, ee_pred=None) -> dict:
    """Metrics of predicted joint angles against the truth.

    Parameters
    ----------
    q_true, q_pred : (T, n) array_like
        Radians; a failed frame is a row of NaN in ``q_pred``.
    ee_true, ee_pred : (T, 3) array_like, optional
        End-effector positions, mm.

    Returns
    -------
    dict
        ``frames``, ``failed``, ``joints`` (a list of dicts with ``mse_deg2``, ``mae_deg``, ``r2``,
        ``median_deg``, ``acc5``, ``acc10``), and ``ee_mean_mm``, ``ee_std_mm`` where given.

    Examples
    --------
    >>> m = joint_metrics([[0.0], [0.1]], [[0.0], [np.nan]])
    >>> m["failed"], m["joints"][0]["mae_deg"], m["joints"][0]["acc5"]
    (1, 0.0, 50.0)
    """
    qt = np.atleast_2d(np.asarray(q_true, dtype=float))
    qp = np.atleast_2d(np.asarray(q_pred, dtype=float))
    if qt.shape != qp.shape:
        raise ValueError(
            f"q_true and q_pred must have the same shape, got {qt.shape} and {qp.shape}"
        )
    ok = np.all(np.isfinite(qp), axis=1)
    T = qt.shape[0]
    err = np.rad2deg(np.abs(_wrap(qp[ok] - qt[ok])))
    joints = []
    for j in range(qt.shape[1]):
        e = err[:, j]
        truth = np.rad2deg(qt[ok, j])
        ss_tot = float(np.sum((truth - truth.mean()) ** 2)) if e.size else np.nan
        ss_res = float(np.sum(e**2))
        joints.append(
            {
                "mse_deg2": float(np.mean(e**2)) if e.size else np.nan,
                "mae_deg": float(np.mean(e)) if e.size else np.nan,
                "r2": 1.0 - ss_res / ss_tot if e.size and ss_tot > 0 else np.nan,
                "median_deg": float(np.median(e)) if e.size else np.nan,
                "max_deg": float(np.max(e)) if e.size else np.nan,
                "acc5": 100.0 * float(np.sum(e < 5)) / T if T else np.nan,
                "acc10": 100.0 * float(np.sum(e < 10)) / T if T else np.nan,
            }
        )
    out = {"frames": int(T), "failed": int(T - ok.sum()), "joints": joints}
    if ee_true is not None and ee_pred is not None:
        et, ep = np.asarray(ee_true, float), np.asarray(ee_pred, float)
        d = np.linalg.norm(ep[ok] - et[ok], axis=1)
        out["ee_mean_mm"] = float(np.mean(d)) if d.size else np.nan
        out["ee_std_mm"] = float(np.std(d)) if d.size else np.nan
    return out


def format_table(rows: dict, *, title: str = "", paper: bool = True) -> str:
    """Text table like the paper's Tables 5-6: one block of rows per method.

    ``rows`` maps a method label to a :func:`joint_metrics` dict.
    """
    lines = [title] if title else []
    n = max((len(m["joints"]) for m in rows.values()), default=0)
    head = f"{'method':<26} {'metric':<10}" + "".join(f"{'q_' + str(j + 1):>9}" for j in range(n))
    head += f"{'EE mean':>10}{'EE std':>9}{'failed':>8}"
    lines += [head, "-" * len(head)]
    for label, m in rows.items():
        for key, name, fmt in (
            ("mse_deg2", "MSE deg2", "{:9.3f}"),
            ("mae_deg", "MAE deg", "{:9.3f}"),
            ("r2", "R2", "{:9.4f}"),
            ("median_deg", "median deg", "{:9.3f}"),
            ("acc5", "Acc5 %", "{:9.1f}"),
            ("acc10", "Acc10 %", "{:9.1f}"),
        ):
            vals = "".join(fmt.format(jm[key]) for jm in m["joints"])
            tail = ""
            if key == "mae_deg":
                tail = f"{m.get('ee_mean_mm', np.nan):10.2f}{m.get('ee_std_mm', np.nan):9.2f}"
                tail += f"{m['failed']:>5}/{m['frames']}"
            lines.append(f"{label if key == 'mse_deg2' else '':<26} {name:<10}{vals}{tail}")
    if paper:
        for label, p in PAPER_TABLES.items():
            vals = "".join(f"{v:9.2f}" for v in p["mae_deg"][:n])
            lines.append(f"{label:<26} {'MAE deg':<10}{vals}{p['ee_mean_mm']:>10}")
    return "\n".join(lines)
