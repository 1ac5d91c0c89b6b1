"""The evaluation's figures (matplotlib, written as PNG): the paper's class-distance matrix
(mean distance from the queries of one class to the database motions of another, darker is
closer) and the classification confusion matrix (top-1 class against true class)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def _figure(matrix: np.ndarray, classes: Sequence[str], *, title: str, colour_label: str,
            cmap: str, xlabel: str, ylabel: str, annotate: bool) -> Any:
    import matplotlib
    from matplotlib.figure import Figure

    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape != (len(classes), len(classes)):
        raise ValueError(f"matrix must be ({len(classes)}, {len(classes)}) for "
                         f"{len(classes)} classes, got {matrix.shape}")
    size = 3.0 + 0.32 * len(classes)
    fig = Figure(figsize=(size + 1.2, size), dpi=110)
    ax = fig.subplots()
    shown = np.ma.masked_invalid(matrix)
    colours = matplotlib.colormaps[cmap].with_extremes(bad="#d0d0d0")
    image = ax.imshow(shown, cmap=colours, interpolation="nearest")
    ticks = np.arange(len(classes))
    ax.set_xticks(ticks, labels=list(classes), rotation=60, ha="right", fontsize=8)
    ax.set_yticks(ticks, labels=list(classes), fontsize=8)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    if annotate:
        for (i, j), value in np.ndenumerate(matrix):
            if np.isfinite(value) and value > 0:
                ax.text(j, i, f"{100 * value:.0f}", ha="center", va="center", fontsize=6,
                        color="white" if value > 0.5 else "black")
    fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04, label=colour_label)
    fig.tight_layout()
    return fig


def class_distance_figure(matrix: np.ndarray, classes: Sequence[str], *, title: str) -> Any:
    """A matplotlib Figure of ``matrix (C, C)``: mean distance from queries of class i (rows)
    to database motions of class j (columns), NaN where no pair was scored (grey); darker
    is closer. Each row is shown divided by its own mean, so that a query class's nearest
    classes stand out even where its distances are all large."""
    matrix = np.asarray(matrix, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        rows = np.array([np.nanmean(r) if np.isfinite(r).any() else np.nan for r in matrix])
        relative = matrix / rows[:, None]
    return _figure(relative, classes, title=title,
                   colour_label="mean distance / row mean (darker = closer)", cmap="magma",
                   xlabel="database class", ylabel="query class", annotate=False)


def confusion_figure(matrix: np.ndarray, classes: Sequence[str], *, title: str) -> Any:
    """A matplotlib Figure of ``matrix (C, C)``: share of the queries of true class i (rows)
    whose top match is of class j (columns), cells in percent; a row sums to 1 (less where
    queries found no candidate)."""
    return _figure(matrix, classes, title=title,
                   colour_label="share of the class's queries (cells: %)", cmap="Blues",
                   xlabel="top-1 class", ylabel="true class", annotate=True)


def save(fig: Any, out: Path) -> None:
    """Write ``fig`` to ``out`` as PNG."""
    fig.savefig(out, format="png")
