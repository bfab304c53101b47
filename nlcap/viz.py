"""Plots of scenes (lanes, past, future, agent ids) with matplotlib's Agg backend."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .scene import Scene

COLORS = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _extent(scene: Scene, samples: np.ndarray | None, margin: float, least: float):
    """Centre and half-width of a square view around the agents' valid positions (past and
    future) and the samples, at least ``least`` metres."""
    pts = [scene.positions[scene.valid]]
    if samples is not None:
        pts.append(np.asarray(samples, np.float64).reshape(-1, 2))
    p = np.concatenate(pts)
    p = p[np.isfinite(p).all(1)]
    if not len(p):
        t0 = scene.n_past - 1
        return scene.positions[scene.focal, t0].astype(np.float64), least
    lo, hi = p.min(0), p.max(0)
    return (lo + hi) / 2, max(least, float((hi - lo).max()) / 2 + margin)


def draw_scene(ax, scene: Scene, samples: np.ndarray | None = None,
               radius: float | None = None, title: str | None = None,
               legend: bool = False) -> None:
    """Draw one scene in world coordinates on a matplotlib axis: lanes (junction lanes in
    sand), each agent's past (solid), ground-truth future (dashed), position at t = 0 (dot,
    labelled ``index + 1: track id``, "(focal)" for the focal agent).

    ``samples``: optional predicted trajectories ``[A, N, Tf, 2]`` (world frame) drawn thin,
    each ending in a small cross. ``radius``: half-width of the view around the focal agent;
    None (the default) fits the agents and samples with a 10 m margin (at least 20 m).
    """
    t0 = scene.n_past - 1
    if radius is None:
        (cx, cy), radius = _extent(scene, samples, 10.0, 20.0)
    else:
        cx, cy = scene.positions[scene.focal, t0]
    for ln in scene.lanes:
        c = ln.centerline
        ax.plot(c[:, 0], c[:, 1], color="#b0b0b0" if not ln.is_intersection else "#d9c89e",
                lw=0.8, zorder=1)
        if len(c) >= 2:
            m = len(c) // 2
            d = c[min(m + 1, len(c) - 1)] - c[max(m - 1, 0)]
            if np.linalg.norm(d) > 0:
                ax.annotate("", xy=c[m] + d * 0.01, xytext=c[m],
                            arrowprops=dict(arrowstyle="->", color="#b0b0b0", lw=0.6))
    for i in range(scene.n_agents):
        col = COLORS[i % len(COLORS)]
        v = scene.valid[i]
        p = scene.positions[i]
        past = np.flatnonzero(v[: scene.n_past])
        fut = np.flatnonzero(v[scene.n_past - 1:]) + scene.n_past - 1
        if past.size:
            ax.plot(p[past, 0], p[past, 1], color=col, lw=2.0, zorder=3)
        if fut.size:
            ax.plot(p[fut, 0], p[fut, 1], color=col, lw=1.2, ls="--", zorder=3)
        if v[t0]:
            ax.scatter([p[t0, 0]], [p[t0, 1]], color=col, s=25, zorder=4)
            label = f"{i + 1}" + (" (focal)" if i == scene.focal else "")
            ax.annotate(f"{label}: {scene.track_ids[i]}", p[t0], fontsize=7, color=col,
                        xytext=(3, 3), textcoords="offset points", zorder=5)
        if samples is not None and i < len(samples):
            for s in samples[i]:
                if not np.isfinite(s).all():
                    continue  # an agent without samples (not among the selected)
                ax.plot(s[:, 0], s[:, 1], color=col, lw=0.7, alpha=0.7, zorder=2)
                ax.scatter([s[-1, 0]], [s[-1, 1]], color=col, marker="x", s=10, lw=0.8,
                           alpha=0.8, zorder=2)
    if legend:
        from matplotlib.lines import Line2D

        ax.legend(handles=[Line2D([], [], color="k", lw=2.0, label="past"),
                           Line2D([], [], color="k", lw=1.2, ls="--", label="future (truth)"),
                           Line2D([], [], color="k", lw=0.7, marker="x", markersize=4,
                                  label="samples")],
                  loc="upper right", fontsize=7, framealpha=0.8)
    ax.set_xlim(cx - radius, cx + radius)
    ax.set_ylim(cy - radius, cy + radius)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or f"{scene.source}: {scene.scenario_id}", fontsize=8)


def plot_scenes(scenes: Sequence[Scene], out: str | Path, cols: int = 2,
                titles: Sequence[str] | None = None) -> Path:
    """Write a PNG with one panel per scene: lanes, past (solid), future (dashed), agent ids."""
    plt = _plt()
    n = len(scenes)
    cols = min(cols, n)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 5 * rows), squeeze=False)
    for k, ax in enumerate(axes.flat):
        if k < n:
            draw_scene(ax, scenes[k], title=None if titles is None else titles[k])
        else:
            ax.axis("off")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_samples(scene: Scene, pred, out: str | Path, agent: int = 0) -> Path:
    """Scene with sampled trajectories (left), and for one agent slot (``agent``, default
    the focal agent) each sample's sentence with its token attention (right): a strip per
    sample, tokens (rows) against future time (columns), on one colour scale from 0 to 1
    (the weights over a sentence's tokens sum to 1 at each step), as in the paper's figure.

    ``pred`` is a :class:`nlcap.model.predictor.ScenePrediction` (world frame).
    """
    plt = _plt()
    n = pred.trajectories.shape[1]
    has_att = pred.token_attention is not None and pred.sentences is not None
    sel = pred.agent_index
    # NaN for agents outside the selection (no samples): zeros would be drawn, and sized
    # into the view, at the world's origin
    samples = np.full((scene.n_agents, n, scene.n_future, 2), np.nan)
    for k, a in enumerate(sel):
        samples[a] = pred.trajectories[k]
    if not has_att:
        fig, ax = plt.subplots(figsize=(6.5, 6.5))
        draw_scene(ax, scene, samples=samples, legend=True)
    else:
        # each strip as tall as its tokens: long sentences keep readable labels
        rows = [max(3, min(pred.token_attention.shape[-1], len(w) + 2))
                for w in pred.sentences[agent]]
        fig = plt.figure(figsize=(13, max(6.5, 0.13 * sum(rows) + 0.45 * n + 1.0)))
        gs = fig.add_gridspec(n, 2, width_ratios=[1.3, 1.0], height_ratios=rows, wspace=0.3,
                              hspace=0.9)
        ax = fig.add_subplot(gs[:, 0])
        draw_scene(ax, scene, samples=samples, legend=True)
        dt = float(scene.dt)
        who = f"agent {sel[agent] + 1}" + (" (focal)" if sel[agent] == scene.focal else "")
        im, strips = None, []
        for s in range(n):
            axs = fig.add_subplot(gs[s, 1])
            strips.append(axs)
            words = pred.sentences[agent][s]
            att = np.asarray(pred.token_attention[agent, s])  # [T, M]
            m = max(1, min(att.shape[1], len(words) + 2))
            tf = att.shape[0]
            im = axs.imshow(att[:, :m].T, aspect="auto", cmap="viridis", vmin=0.0, vmax=1.0,
                            interpolation="nearest", extent=(0.5 * dt, (tf + 0.5) * dt,
                                                             m - 0.5, -0.5))
            axs.set_yticks(range(m))
            axs.set_yticklabels((["<bos>"] + list(words) + ["<eos>"])[:m], fontsize=6)
            axs.tick_params(axis="x", labelsize=6)
            if s < n - 1:
                axs.set_xticklabels([])
            fixed = " (given)" if pred.fixed[agent] else ""
            axs.set_title(f"sample {s}{fixed}: {' '.join(words) or '(no words)'}", fontsize=7,
                          loc="left")
        axs.set_xlabel("future time (s)", fontsize=7)
        cb = fig.colorbar(im, ax=strips, fraction=0.03, pad=0.02, aspect=60)
        cb.set_label("token attention", fontsize=7)
        cb.ax.tick_params(labelsize=6)
        fig.suptitle(f"{scene.scenario_id}: {n} samples; sentences and attention of {who}",
                     fontsize=9)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out
