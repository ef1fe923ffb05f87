"""Offline metrics of a policy on labelled frames, computed by scikit-learn, and the paper-style plots."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from edgebc.runtime import tables
from edgebc.runtime.actions import ACTIONS, NUM_ACTIONS


def classification_metrics(y_true, y_pred) -> dict:
    """Accuracy, macro and weighted precision/recall/F1, the per-class report and the confusion matrix
    (rows = true action, columns = predicted, in ``ACTIONS`` order)."""
    from sklearn.metrics import accuracy_score, classification_report, confusion_matrix, precision_recall_fscore_support

    y_true = np.asarray(y_true, dtype=np.int64)
    y_pred = np.asarray(y_pred, dtype=np.int64)
    labels = list(range(NUM_ACTIONS))
    out: dict = {"n": int(len(y_true)), "accuracy": float(accuracy_score(y_true, y_pred)) if len(y_true) else 0.0}
    for avg in ("macro", "weighted"):
        p, r, f, _ = precision_recall_fscore_support(y_true, y_pred, labels=labels, average=avg, zero_division=0)
        out[avg] = {"precision": float(p), "recall": float(r), "f1": float(f)}
    report = classification_report(
        y_true, y_pred, labels=labels, target_names=list(ACTIONS), output_dict=True, zero_division=0
    )
    out["per_class"] = {
        name: {
            "precision": report[name]["precision"],
            "recall": report[name]["recall"],
            "f1": report[name]["f1-score"],
            "support": int(report[name]["support"]),
        }
        for name in ACTIONS
    }
    out["confusion"] = confusion_matrix(y_true, y_pred, labels=labels).tolist()
    return out


def markdown_table(metrics_by_part: dict[str, dict]) -> str:
    """A short table for people: one row per split."""
    rows = [
        (part, m["n"], f"{m['accuracy']:.4f}", f"{m['macro']['f1']:.4f}", f"{m['weighted']['f1']:.4f}")
        for part, m in metrics_by_part.items()
        if m
    ]
    return tables.markdown_table(("split", "n", "accuracy", "macro F1", "weighted F1"), rows, align="lrrrr")


def plot_confusion(confusion, path: str | os.PathLike, title: str = "") -> Path:
    """A row-normalised confusion matrix (each true action's row sums to 1), like the paper's figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cm = np.asarray(confusion, dtype=float)
    norm = cm / np.maximum(cm.sum(1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(4.2, 3.8), dpi=120)
    im = ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    for i in range(cm.shape[0]):
        for j in range(cm.shape[1]):
            ax.text(
                j,
                i,
                f"{norm[i, j]:.2f}",
                ha="center",
                va="center",
                color="white" if norm[i, j] > 0.5 else "black",
                fontsize=9,
            )
    ax.set_xticks(range(NUM_ACTIONS), ACTIONS)
    ax.set_yticks(range(NUM_ACTIONS), ACTIONS)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(title or "normalised confusion matrix", fontsize=10)
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    return _save(fig, path)


def plot_curve(rows: list[dict], path: str | os.PathLike) -> Path:
    """Loss and accuracy per epoch, train and validation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(8, 3.2), dpi=110)
    a.plot(ep, [r["train_loss"] for r in rows], label="train")
    a.plot(ep, [r["val_loss"] for r in rows], label="val")
    a.set_xlabel("epoch")
    a.set_ylabel("loss")
    a.legend()
    b.plot(ep, [r["train_acc"] for r in rows], label="train")
    b.plot(ep, [r["val_acc"] for r in rows], label="val")
    b.set_xlabel("epoch")
    b.set_ylabel("accuracy")
    b.legend()
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path) -> Path:
    import io

    import matplotlib.pyplot as plt

    from edgebc.runtime.atomic import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())
