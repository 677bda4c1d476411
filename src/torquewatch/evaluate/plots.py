"""Plots (matplotlib, imported lazily, Agg backend: files only)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..detect import Decision
from ..samples import SampleLog

__all__ = ["plot_torques", "plot_scores", "save_alarm_image", "plot_roc", "plot_delays", "force_colours",
           "save_sensitivity_image"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _shade_contacts(ax, log: SampleLog) -> None:
    from .metrics import contact_intervals

    if log.contact is None:
        return
    for start, stop in contact_intervals(log.contact):
        ax.axvspan(log.t[start], log.t[stop - 1], color="tab:green", alpha=0.15, lw=0)


def _mark_alarm(ax, decisions: list[Decision]) -> None:
    first = next((d for d in decisions if d.collision), None)
    if first is not None:
        ax.axvline(first.t, color="tab:red", lw=1.2, ls="--")


def plot_torques(log: SampleLog, decisions: list[Decision], joint_names: tuple[str, ...], path: Path, *,
                 title: str) -> Path:
    """Measured vs predicted joint torque per joint, contact interval shaded, first alarm dashed."""
    plt = _pyplot()
    nq = log.nq
    predicted = np.array([d.predicted_tau if d.predicted_tau is not None else np.full(nq, np.nan) for d in decisions])
    fig, axes = plt.subplots(nq, 1, figsize=(10, 1.6 * nq + 1), sharex=True)
    for j, ax in enumerate(np.atleast_1d(axes)):
        ax.plot(log.t, log.tau[:, j], color="0.35", lw=0.7, label="measured")
        ax.plot(log.t, predicted[:, j], color="tab:blue", lw=1.0, label="predicted")
        _shade_contacts(ax, log)
        _mark_alarm(ax, decisions)
        ax.set_ylabel(f"{joint_names[j]}\n(N·m)", fontsize=8)
        ax.tick_params(labelsize=8)
    axes[0].legend(loc="upper right", fontsize=8, ncol=2)
    axes[0].set_title(title + "  (green: contact, red dashes: first alarm)", fontsize=10)
    axes[-1].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_scores(runs: dict[str, tuple[SampleLog, list[Decision]]], path: Path, *, title: str) -> Path:
    """Detector score against its threshold for each run, contact shaded, first alarm dashed."""
    plt = _pyplot()
    fig, axes = plt.subplots(len(runs), 1, figsize=(10, 2.6 * len(runs) + 0.6), sharex=False)
    for ax, (name, (log, decisions)) in zip(np.atleast_1d(axes), runs.items()):
        score = np.array([d.score for d in decisions], dtype=float)
        threshold = np.array([d.threshold for d in decisions], dtype=float)
        positive = score[np.isfinite(score)]
        if positive.size and np.nanmax(positive) > 20 * np.nanmax(threshold) and np.all(positive > 0):
            ax.set_yscale("log")
        ax.plot(log.t, score, color="tab:blue", lw=0.8, label="score")
        ax.plot(log.t, threshold, color="tab:red", lw=1.0, label="threshold")
        _shade_contacts(ax, log)
        _mark_alarm(ax, decisions)
        ax.set_title(name, fontsize=9)
        ax.set_ylabel("score")
        ax.legend(loc="upper left", fontsize=8)
    np.atleast_1d(axes)[-1].set_xlabel("t (s)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def save_alarm_image(image: np.ndarray, path: Path, *, caption: str) -> Path:
    plt = _pyplot()
    band = 60
    fig = plt.figure(figsize=(image.shape[1] / 100, (image.shape[0] + band) / 100), dpi=100)
    ax = fig.add_axes([0, 0, 1, image.shape[0] / (image.shape[0] + band)])
    ax.imshow(image)
    ax.axis("off")
    fig.text(0.5, 1 - band / 2 / (image.shape[0] + band), caption, ha="center", va="center", fontsize=9)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_roc(rocs: dict[str, tuple[list[float], list[float]]], aucs: dict[str, float | None], path: Path) -> Path:
    """ROC curves (contact windows against contact-free windows), one per detector."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 5))
    for name, (fpr, tpr) in rocs.items():
        auc = aucs.get(name)
        ax.step(fpr, tpr, where="post", label=f"{name} (AUC {auc:.3f})" if auc is not None else name)
    ax.plot([0, 1], [0, 1], color="0.7", lw=0.8, ls=":")
    ax.set_xlabel("false-positive rate (contact-free windows)")
    ax.set_ylabel("true-positive rate (contacts)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_delays(delays: dict[str, list[float]], path: Path) -> Path:
    """Distribution of detection delays (ms), one box per detector."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    names = [name for name, values in delays.items() if values]
    if names:
        ax.boxplot([np.asarray(delays[n]) * 1000 for n in names], tick_labels=names, showfliers=True)
    ax.set_ylabel("detection delay (ms)")
    ax.set_yscale("symlog", linthresh=100)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_detection_by_force(by_link: dict[str, dict[str, dict[str, float | None]]], link_names: tuple[str, ...],
                            path: Path) -> Path:
    """Detection rate against push force (N, log scale), one panel per detector, one line per link."""
    plt = _pyplot()
    kinds = list(by_link)
    fig, axes = plt.subplots(1, max(1, len(kinds)), figsize=(4.2 * max(1, len(kinds)), 3.4), sharey=True,
                             squeeze=False)
    for ax, kind in zip(axes[0], kinds):
        for link, rates in sorted(by_link[kind].items(), key=lambda item: int(item[0])):
            forces = [float(f) for f, r in rates.items() if r is not None]
            values = [r for r in rates.values() if r is not None]
            ax.plot(forces, values, marker="o", label=link_names[int(link)].replace("left_", ""))
        ax.set_xscale("log")
        ax.set_xticks([3, 5, 10, 20, 40], labels=["3", "5", "10", "20", "40"])
        ax.set_xticks([], minor=True)
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel("push force (N)")
        ax.set_title(kind)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("detected")
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def force_colours(force_n: np.ndarray, *, low_n: float = 1.0, high_n: float = 150.0) -> np.ndarray:
    """RGBA (P, 4) of minimum detectable forces (P,) N on a log colour scale from ``low_n`` (green: a light touch
    is felt) to ``high_n`` (red); points above ``high_n`` (unfelt) black."""
    import matplotlib

    from matplotlib.colors import LogNorm

    rgba = matplotlib.colormaps["RdYlGn_r"](LogNorm(low_n, high_n, clip=True)(np.asarray(force_n, dtype=float)))
    rgba = np.asarray(rgba, dtype=float)
    rgba[np.asarray(force_n) > high_n] = (0.05, 0.05, 0.05, 1.0)
    return rgba


def save_sensitivity_image(images: dict[str, np.ndarray], path: Path, *, title: str, low_n: float = 1.0,
                           high_n: float = 150.0, links: dict[str, tuple[float, float]] | None = None) -> Path:
    """The rendered sensitivity maps (one panel per entry of ``images``: caption -> RGB image) side by side, with
    their colour scale in N (:func:`force_colours`) and the unfelt points' marker explained; ``links``: link name
    -> (median normal, median worst-direction minimum, N), tabulated under the maps, every link by its name."""
    import matplotlib
    from matplotlib.colors import LogNorm

    plt = _pyplot()
    panels = list(images.items())
    height, width = panels[0][1].shape[:2]
    table_height = 0.0 if not links else 0.22 * (len(links) + 1) + 0.3
    fig, axes = plt.subplots(1, len(panels), figsize=(len(panels) * width / 100 + 1.2,
                                                      height / 100 + 0.9 + table_height), dpi=100, squeeze=False)
    if links:
        fig.subplots_adjust(bottom=table_height / (height / 100 + 0.9 + table_height))
        cells = [[name, "inf" if not np.isfinite(a) else f"{a:.1f}", "inf" if not np.isfinite(b) else f"{b:.1f}"]
                 for name, (a, b) in links.items()]
        table = fig.add_axes([0.08, 0.01, 0.84, table_height / (height / 100 + 0.9 + table_height) - 0.02])
        table.axis("off")
        drawn = table.table(cellText=cells, colLabels=["link", "median, normal (N)", "median, worst direction (N)"],
                            loc="center", cellLoc="left")
        drawn.auto_set_font_size(False)
        drawn.set_fontsize(8)
    for ax, (caption, image) in zip(axes[0], panels):
        ax.imshow(image)
        ax.set_title(caption, fontsize=10)
        ax.axis("off")
    mappable = matplotlib.cm.ScalarMappable(norm=LogNorm(low_n, high_n), cmap=matplotlib.colormaps["RdYlGn_r"])
    bar = fig.colorbar(mappable, ax=axes[0].tolist(), fraction=0.025, pad=0.01)
    bar.set_label(f"minimum detectable force (N); black: over {high_n:g} N", fontsize=9)
    fig.suptitle(title, fontsize=11)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
