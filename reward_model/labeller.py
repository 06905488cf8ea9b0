"""The terminal labeller: a human as a preference source (``navistar label --connect ...``).

For each query it draws both segments side by side into a PNG (robot path
coloured by time, humans' paths, the goal; with ``--gif`` also an animation,
both sides stepping in sync), prints the image's path and a text summary of each segment, and reads
one key: ``l`` left better, ``r`` right better, ``e`` equal, ``s`` skip,
``q`` quit. The label goes to the reward model like any other source's; the
acknowledgement (or the reason for a rejection, e.g. the query expired while
you were thinking) is printed.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from protocol import Keys, Message
from reward_model.sources import PreferenceClient, label_with_retry
from reward_model.teacher import TeacherConfig
from runtime.node import Node
from runtime.session import ZenohConfig

KEYS = {"l": "left", "r": "right", "e": "equal", "s": "skip"}


def reconstruct(arrays: Mapping[str, np.ndarray], time_step: float) -> dict[str, np.ndarray]:
    """Robot path (L+1, 2), humans (L, N, 2) and goal (2,) in the frame of the segment's first step."""
    robot = np.asarray(arrays["robot"], np.float64)
    action = np.asarray(arrays["action"], np.float64)
    agents = np.asarray(arrays["agents"], np.float64)[:, -1]
    visible = np.asarray(arrays["visible"])[:, -1] != 0
    L = len(robot)
    goal = robot[0, :2].copy()
    pos = np.zeros((L + 1, 2))
    humans = np.full((L, agents.shape[1] - 1, 2), np.nan)
    for t in range(L):
        to_goal = goal - pos[t]
        theta = np.arctan2(to_goal[1], to_goal[0]) - np.arctan2(robot[t, 1], robot[t, 0])
        c, s = np.cos(theta), np.sin(theta)
        rot = np.array([[c, -s], [s, c]])
        h = agents[t, 1:, :2] @ rot.T + pos[t]
        humans[t] = np.where(visible[t, 1:, None], h, np.nan)
        v = action[t]
        speed = np.linalg.norm(v)
        vmax = robot[t, 4]
        if speed > vmax > 0:
            v = v * vmax / speed
        pos[t + 1] = pos[t] + rot @ v * time_step
    return {"robot": pos, "humans": humans, "goal": goal}


def summary(arrays: Mapping[str, np.ndarray], cfg: TeacherConfig | None = None) -> dict[str, float | str | int]:
    cfg = cfg or TeacherConfig()
    valid = np.asarray(arrays["valid"]) != 0
    k = int(valid.sum())
    g0 = np.linalg.norm(np.asarray(arrays["robot"])[0, :2])
    g1 = np.linalg.norm(np.asarray(arrays["next_robot"])[k - 1, :2])
    humans = np.asarray(arrays["next_agents"], np.float64)[:k, -1, 1:]
    vis = np.asarray(arrays["next_visible"])[:k, -1, 1:] != 0
    radius = np.asarray(arrays["next_robot"])[:k, 5]
    dist = np.where(vis, np.linalg.norm(humans[..., :2], axis=-1) - humans[..., 4] - radius[:, None], np.inf)
    closest = dist.min(axis=1)
    end = "continues"
    if np.asarray(arrays["terminated"])[k - 1]:
        end = "arrived" if g1 < radius[-1] + 1e-6 else "collision"
    elif np.asarray(arrays["truncated"])[k - 1]:
        end = "timeout"
    return {"steps": k, "progress_m": float(g0 - g1), "closest_m": float(closest.min()) if k else float("inf"),
            "uncomfortable_steps": int((closest < cfg.discomfort_dist).sum()), "end": end}


def summary_text(name: str, s: Mapping) -> str:
    closest = "none visible" if not np.isfinite(s["closest_m"]) else f"{s['closest_m']:.2f} m"
    return (f"{name:>5}: {s['steps']} steps, progress {s['progress_m']:+.2f} m, closest human {closest}, "
            f"{s['uncomfortable_steps']} steps within 0.45 m, end: {s['end']}")


def _pair_tracks(query: Message) -> list[tuple[dict[str, np.ndarray], dict]]:
    """(reconstructed tracks, summary) of the valid steps of each side of ``query``."""
    dt = float(query.meta["time_step"])
    sides = []
    for side in (0, 1):
        arrays = {k: v[side] for k, v in query.arrays.items()}
        k = int(np.asarray(arrays["valid"]).sum())
        arrays = {n: v[:k] for n, v in arrays.items()}
        sides.append((reconstruct(arrays, dt), summary({**arrays, "valid": np.ones(k)})))
    return sides


def _draw_pair(fig, axes, query: Message, sides, upto: int | None = None) -> None:
    """Draw both sides into ``axes`` up to step ``upto`` (None = the whole segment), on fixed limits."""
    import matplotlib.pyplot as plt

    for side, (ax, (rec, s)) in enumerate(zip(axes, sides, strict=True)):
        ax.clear()
        points = np.concatenate([rec["robot"], rec["humans"].reshape(-1, 2), rec["goal"][None]])
        points = points[~np.isnan(points[:, 0])]
        lo, hi = points.min(axis=0) - 0.6, points.max(axis=0) + 0.6
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        n = len(rec["humans"])
        t_h = n - 1 if upto is None else min(upto, n - 1)
        t_r = len(rec["robot"]) - 1 if upto is None else min(upto, len(rec["robot"]) - 1)
        for i in range(rec["humans"].shape[1]):
            track = rec["humans"][: t_h + 1, i]
            ax.plot(track[:, 0], track[:, 1], "-", color="tab:blue", alpha=0.5)
            last = track[~np.isnan(track[:, 0])]
            if len(last):
                ax.add_patch(plt.Circle(last[-1], 0.3, color="tab:blue", alpha=0.4))
        robot = rec["robot"][: t_r + 1]
        ax.scatter(robot[:, 0], robot[:, 1], c=np.arange(len(robot)), cmap="viridis", s=12,
                   vmin=0, vmax=len(rec["robot"]) - 1)
        ax.add_patch(plt.Circle(robot[-1], 0.3, color="tab:green", alpha=0.6))
        ax.plot(*rec["goal"], "r*", markersize=14)
        ax.set_aspect("equal")
        step = "" if upto is None else f"  step {t_r}/{len(rec['robot']) - 1}"
        ax.set_title(f"{'LEFT' if side == 0 else 'RIGHT'}: {s['end']}, progress {s['progress_m']:+.1f} m{step}\n"
                     f"{s['uncomfortable_steps']} steps within 0.45 m")
    fig.suptitle(f"query {query.meta['query_id']}: which robot behaves better?  l / r / e (equal) / s (skip)",
                 fontsize=10)
    fig.subplots_adjust(top=0.82, wspace=0.25)


def render_pair(query: Message, path: str | Path) -> Path:
    """Draw the query's two segments side by side into ``path`` (PNG): whole paths, robot coloured by time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    try:
        _draw_pair(fig, axes, query, _pair_tracks(query))
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=80)
    finally:
        plt.close(fig)
    return path


def render_pair_gif(query: Message, path: str | Path, fps: int = 8) -> Path:
    """Animate both segments side by side, step by step and in sync, into ``path`` (GIF)."""
    import matplotlib.pyplot as plt

    from crowd_env.render import write_gif

    sides = _pair_tracks(query)
    fig, axes = plt.subplots(1, 2, figsize=(10, 5), dpi=60)
    steps = max(len(rec["robot"]) for rec, _ in sides)
    return write_gif(fig, lambda t: _draw_pair(fig, axes, query, sides, upto=t), steps, path, fps)


def run_labeller(keys: Keys, zenoh_config: ZenohConfig, source_id: str = "human-0", out_dir: str | Path = "labels",
                 read: Callable[[str], str] = input, write: Callable[[str], None] = print,
                 max_labels: int | None = None, idle_wait_s: float = 1.0, gif: bool = False,
                 find_run_s: float = 10.0) -> int:
    """Label queries interactively until ``q`` (or ``max_labels``); returns the labels accepted.

    ``gif``: also write an animation of the pair (``<query_id>.gif``, ~1 s to render per query).
    ``find_run_s``: how long to look for the run's reward model before saying the run is unknown.
    """
    node = Node("source", source_id, keys, zenoh_config)
    client = PreferenceClient(node, source_id)
    try:
        client.require_reward_model(find_run_s, say=write)
    except BaseException:
        node.close()
        raise
    accepted = 0
    waiting_said = False
    try:
        while max_labels is None or accepted < max_labels:
            query = client.fetch()
            if query is None or query.type == "no_query":
                if not waiting_said:
                    write("waiting for queries from the reward model ..."
                          + (f" ({query.meta['reason']})" if query is not None else " (no answer)"))
                    waiting_said = True
                node.stop.wait(idle_wait_s)
                if node.stop.is_set():
                    break
                continue
            waiting_said = False
            qid = query.meta["query_id"]
            image = render_pair(query, Path(out_dir) / f"{qid}.png")
            write(f"\nquery {qid} (offer {query.meta['offer']}, answer within {query.meta['expires_in']:.0f} s; "
                  f"{query.meta['labels']}/{query.meta['budget']} labels so far)\n  image: {image}")
            if gif:
                write(f"  animation: {render_pair_gif(query, Path(out_dir) / f'{qid}.gif')}")
            for side in (0, 1):
                arrays = {k: v[side] for k, v in query.arrays.items()}
                write("  " + summary_text("left" if side == 0 else "right", summary(arrays)))
            key = ""
            while key not in KEYS and key != "q" and not node.stop.is_set():
                key = read("  better? [l]eft [r]ight [e]qual [s]kip [q]uit: ").strip().lower()[:1]
            if key == "q" or node.stop.is_set():  # Ctrl-C sets the node's stop (then Enter ends the prompt)
                break
            ack = label_with_retry(client, qid, KEYS[key])
            if ack is None:
                write("  no acknowledgement from the reward model (is it running?)")
            elif ack.meta["accepted"]:
                accepted += 1
                write(f"  stored ({ack.meta['labels']} labels in total)")
            else:
                write(f"  rejected: {ack.meta['reason']} ({ack.meta['detail']})")
    finally:
        node.close()
    return accepted
