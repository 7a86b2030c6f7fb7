"""Classifier metrics like the serial-arm paper's Tables 3-4: per-class precision, recall,
F-score and support, and the overall accuracy (written in numpy; the project does not depend on
scikit-learn, whose ``classification_report`` this mirrors)."""

from __future__ import annotations

import numpy as np

__all__ = ["classification_report", "format_classification"]


def classification_report(y_true, y_pred, n_classes: int) -> dict:
    """Per-class metrics of predicted class indices.

    Parameters
    ----------
    y_true, y_pred : (N,) int array_like
    n_classes : int

    Returns
    -------
    dict
        ``accuracy`` (share of correct frames, 0-1), ``precision``, ``recall``, ``f1`` and
        ``support`` as ``(n_classes,)`` arrays (NaN where undefined: a class never predicted has
        no precision, a class absent from the truth no recall), and their ``macro`` means over the
        classes present in the truth.

    Examples
    --------
    >>> r = classification_report([0, 0, 1, 1], [0, 1, 1, 1], 3)
    >>> r["accuracy"], r["precision"][:2].tolist(), r["recall"][:2].tolist()
    (0.75, [1.0, 0.6666666666666666], [0.5, 1.0])
    >>> int(r["support"][2]), bool(np.isnan(r["recall"][2]))
    (0, True)
    """
    t = np.asarray(y_true, dtype=np.int64).ravel()
    p = np.asarray(y_pred, dtype=np.int64).ravel()
    if t.shape != p.shape:
        raise ValueError(f"y_true and y_pred must have the same length, got {t.size} and {p.size}")
    k = int(n_classes)
    if t.size and (min(t.min(), p.min()) < 0 or max(t.max(), p.max()) >= k):
        raise ValueError(f"class indices must lie in [0, {k}), got {min(t.min(), p.min())}..{max(t.max(), p.max())}")
    cm = np.zeros((k, k), np.int64)
    np.add.at(cm, (t, p), 1)
    tp = np.diag(cm).astype(float)
    support, predicted = cm.sum(1), cm.sum(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        precision = np.where(predicted > 0, tp / predicted, np.nan)
        recall = np.where(support > 0, tp / support, np.nan)
        pr = np.nan_to_num(precision) + np.nan_to_num(recall)
        f1 = np.where(
            support > 0, np.where(pr > 0, 2 * np.nan_to_num(precision) * np.nan_to_num(recall) / pr, 0.0), np.nan
        )
    present = support > 0
    return {
        "accuracy": float(tp.sum() / t.size) if t.size else float("nan"),
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "support": support,
        "confusion": cm,
        "macro": {
            "precision": float(np.nanmean(np.nan_to_num(precision[present]))) if present.any() else float("nan"),
            "recall": float(np.nanmean(recall[present])) if present.any() else float("nan"),
            "f1": float(np.nanmean(f1[present])) if present.any() else float("nan"),
        },
    }


def format_classification(report: dict, window=None, *, title: str = "") -> str:
    """A text table: one row per class present in the truth or the predictions."""
    lines = [title] if title else []
    lines.append(f"{'class':<16}{'precision':>10}{'recall':>8}{'F':>7}{'support':>9}")
    for c in range(len(report["support"])):
        if report["support"][c] == 0 and report["confusion"][:, c].sum() == 0:
            continue
        if window is not None:
            lo = np.rad2deg(window.lo + c * window.step)
            label = f"{lo:+.0f}..{lo + np.rad2deg(window.step):+.0f} deg"
        else:
            label = str(c)
        pr, rc, f = report["precision"][c], report["recall"][c], report["f1"][c]
        lines.append(f"{label:<16}{pr:>10.3f}{rc:>8.3f}{f:>7.3f}{report['support'][c]:>9d}")
    m = report["macro"]
    lines.append(
        f"{'macro':<16}{m['precision']:>10.3f}{m['recall']:>8.3f}{m['f1']:>7.3f}"
        f"   accuracy {100 * report['accuracy']:.1f} %"
    )
    return "\n".join(lines)
