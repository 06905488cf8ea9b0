"""Render the STAR encoder's attention maps (``StarEncoder(..., return_attention=True)``).

One PNG per call, for one sample of the batch, every map averaged over heads:

* spatial attention at the newest step (agents x agents);
* temporal attention of every agent (steps x steps; steps labelled by age,
  ``t`` = newest);
* cross-modal (spatial queries, temporal queries) and self attention, shown
  at agent level: the query tokens of the newest step, and for every key
  agent and modality the attention summed over its T steps (rows still sum
  to 1). Labels ``S:`` / ``T:`` name the modality.

Agent 0 is the robot ("robot"), agents 1..N are "h1".."hN". Rows of agents
not visible at that step are all zero.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

MAP_KEYS = ("spatial", "temporal", "cross_spatial", "cross_temporal", "self")


def agent_labels(num_agents: int) -> list[str]:
    """["robot", "h1", ..., "hN"] for N+1 = ``num_agents``."""
    return ["robot"] + [f"h{i}" for i in range(1, num_agents)]


def step_labels(T: int) -> list[str]:
    """Slot labels by age: ["t-(T-1)", ..., "t-1", "t"]."""
    return [f"t-{T - 1 - t}" if t < T - 1 else "t" for t in range(T)]


def _to_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().float().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _agent_level(weights: np.ndarray, T: int, M: int, query_groups: int) -> np.ndarray:
    """(Lq, Lk) token map -> newest-step queries x (modality, agent) keys summed over steps."""
    q = weights.reshape(query_groups, T, M, -1)[:, T - 1].reshape(query_groups * M, -1)
    groups = q.shape[1] // (T * M)
    return q.reshape(query_groups * M, groups, T, M).sum(axis=2).reshape(query_groups * M, groups * M)


def _heatmap(ax: Any, data: np.ndarray, xlabels: list[str], ylabels: list[str], title: str,
             xlabel: str, ylabel: str) -> Any:
    im = ax.imshow(data, vmin=0.0, vmax=max(float(data.max()), 1e-6), cmap="viridis")
    ax.set_xticks(range(len(xlabels)), xlabels, rotation=90, fontsize=7)
    ax.set_yticks(range(len(ylabels)), ylabels, fontsize=7)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel(xlabel, fontsize=8)
    ax.set_ylabel(ylabel, fontsize=8)
    return im


def plot_attention_maps(maps: dict, sample: int, path: str | Path) -> Path:
    """Write the attention maps of batch element ``sample`` as a PNG at ``path``; return it."""
    missing = [k for k in MAP_KEYS if k not in maps]
    if missing:
        raise KeyError(f"attention maps lack {missing}; expected keys {list(MAP_KEYS)}")
    spatial = _to_numpy(maps["spatial"])
    B, T, _, M, _ = spatial.shape
    if not -B <= sample < B:
        raise IndexError(f"sample {sample} out of range for a batch of {B}")
    spatial = spatial[sample].mean(axis=1)  # (T, M, M)
    temporal = _to_numpy(maps["temporal"])[sample].mean(axis=1)  # (M, T, T)
    cross_s = _agent_level(_to_numpy(maps["cross_spatial"])[sample].mean(axis=0), T, M, 1)
    cross_t = _agent_level(_to_numpy(maps["cross_temporal"])[sample].mean(axis=0), T, M, 1)
    self_map = _agent_level(_to_numpy(maps["self"])[sample].mean(axis=0), T, M, 2)

    agents = agent_labels(M)
    steps = step_labels(T)
    both = [f"S:{a}" for a in agents] + [f"T:{a}" for a in agents]

    ncols_t = min(M, 6)
    nrows_t = -(-M // ncols_t)
    # A bare Figure on the Agg canvas: no pyplot, no global backend switch.
    fig = Figure(figsize=(3.2 * max(ncols_t, 4), 3.2 * (2 + nrows_t)), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2 + nrows_t, max(ncols_t, 4))

    ax = fig.add_subplot(grid[0, 0:2])
    im = _heatmap(ax, spatial[T - 1], agents, agents, "spatial attention (newest step)",
                  "key agent", "query agent")
    fig.colorbar(im, ax=ax, shrink=0.8)
    ax = fig.add_subplot(grid[0, 2:4])
    im = _heatmap(ax, self_map, both, both, "self attention (newest-step queries)",
                  "key (modality:agent, summed over steps)", "query (modality:agent)")
    fig.colorbar(im, ax=ax, shrink=0.8)
    ax = fig.add_subplot(grid[1, 0:2])
    im = _heatmap(ax, cross_s, both, agents, "cross-modal attention, spatial queries",
                  "key (modality:agent, summed over steps)", "query agent (S, newest step)")
    fig.colorbar(im, ax=ax, shrink=0.8)
    ax = fig.add_subplot(grid[1, 2:4])
    im = _heatmap(ax, cross_t, both, agents, "cross-modal attention, temporal queries",
                  "key (modality:agent, summed over steps)", "query agent (T, newest step)")
    fig.colorbar(im, ax=ax, shrink=0.8)
    for i in range(M):
        ax = fig.add_subplot(grid[2 + i // ncols_t, i % ncols_t])
        _heatmap(ax, temporal[i], steps, steps, f"temporal attention: {agents[i]}", "key step",
                 "query step")
    fig.suptitle(f"STAR attention maps, sample {sample} (mean over heads)")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100, format="png")
    return out


__all__ = ["agent_labels", "plot_attention_maps", "step_labels"]
