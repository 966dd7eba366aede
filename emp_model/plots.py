"""Evaluation plots (matplotlib, Agg backend: files only, no display needed).

- `plot_scenario`: one scenario in the focal frame: lane centre lines, every agent's observed history,
  the focal agent's ground-truth future, the K predicted modes labelled with their probabilities, and
  the constant-velocity prediction.
- `plot_horizon`: mean displacement error against the prediction horizon for the model's most
  probable mode, its best mode (min-FDE among the top 6) and the constant-velocity baseline.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # before pyplot: headless servers and worker processes have no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from emp_data.scene import Scene  # noqa: E402
from emp_model.evaluate import EvalResult  # noqa: E402

MODE_COLOURS = ("#d62728", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#bcbd22", "#17becf", "#7f7f7f")


def _safe_name(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in text)[:80]


def plot_scenario(scene: Scene, example: dict[str, Any], path: str | Path, model_label: str = "EMP") -> Path:
    """One scenario PNG (focal frame, metres) from a normalized scene and its `evaluate` example."""
    path = Path(path)
    fig, ax = plt.subplots(figsize=(8, 8), dpi=100)
    for pts, mask in zip(example["lane_positions"], example["lane_padding_mask"], strict=True):
        keep = ~mask
        ax.plot(pts[keep, 0], pts[keep, 1], color="#cccccc", lw=1.0, zorder=1)
    d = scene.dense()
    cur = scene.current_step
    hist_valid = d["valid"][:, : cur + 1]
    for a in range(scene.num_agents):
        v = hist_valid[a]
        if not v.any():
            continue
        focal = a == scene.focal_agent
        xs, ys = d["x"][a, : cur + 1][v], d["y"][a, : cur + 1][v]
        ax.plot(xs, ys, color="#1f77b4" if focal else "#555555", lw=2.0 if focal else 1.0, zorder=3 if focal else 2)
        if v[-1]:
            ax.scatter(xs[-1:], ys[-1:], s=30 if focal else 12, color="#1f77b4" if focal else "#555555", zorder=4)
    gt = example["ground_truth"]
    ax.plot(gt[:, 0], gt[:, 1], color="#2ca02c", lw=2.5, label="ground truth", zorder=5)
    cv = example["constant_velocity"]
    ax.plot(cv[:, 0], cv[:, 1], color="black", lw=1.2, ls="--", label="constant velocity", zorder=5)
    order = np.argsort(-example["probability"], kind="stable")
    for rank, k in enumerate(order):
        traj, p = example["y_hat"][k], float(example["probability"][k])
        colour = MODE_COLOURS[rank % len(MODE_COLOURS)]
        ax.plot(
            traj[:, 0],
            traj[:, 1],
            color=colour,
            lw=1.5,
            alpha=0.9,
            zorder=6,
            label=f"{model_label} mode {rank + 1}: p={p:.2f}",
        )
        ax.scatter(traj[-1:, 0], traj[-1:, 1], color=colour, s=20, zorder=7)
        ax.annotate(f"{p:.2f}", traj[-1], textcoords="offset points", xytext=(4, 4), fontsize=8, color=colour)
    # frame the focal agent's motion, not the whole +-150 m lane box
    pts = [gt, cv, example["y_hat"].reshape(-1, 2)]
    fv = hist_valid[scene.focal_agent]
    pts.append(np.stack([d["x"][scene.focal_agent, : cur + 1][fv], d["y"][scene.focal_agent, : cur + 1][fv]], 1))
    allp = np.concatenate(pts)
    lo, hi = allp.min(0), allp.max(0)
    centre, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2 + 15.0, 25.0)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, focal frame)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{example['scenario_id']}  track {example['track_id']}", fontsize=10)
    ax.legend(loc="upper left", fontsize=7)
    ax.grid(alpha=0.3)
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.09, top=0.93)  # tight_layout draws twice: slow
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_horizon(result: EvalResult, path: str | Path, model_label: str = "EMP") -> Path:
    """Mean displacement error (m) against the horizon (s), model and constant velocity."""
    path = Path(path)
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=100)
    t = result.horizon_s
    k = result.ks[1]
    ax.plot(t, result.horizon_error["model_top1"], color="#d62728", lw=2, label=f"{model_label}, most probable mode")
    ax.plot(t, result.horizon_error["model_best"], color="#ff7f0e", lw=2, label=f"{model_label}, best of {k} (min FDE)")
    ax.plot(t, result.horizon_error["constant_velocity"], color="black", lw=1.5, ls="--", label="constant velocity")
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel("mean displacement error (m)")
    ax.set_title(f"Displacement error against horizon ({result.scenarios} scenarios)")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_xlim(0, t[-1] if t else 1)
    ax.set_ylim(bottom=0)
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.09, top=0.93)  # tight_layout draws twice: slow
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def write_plots(store: Any, result: EvalResult, out_dir: str | Path, model_label: str = "EMP") -> list[Path]:
    """The horizon plot and one PNG per kept example (scenario_<n>_<id>.png) in `out_dir`."""
    out_dir = Path(out_dir)
    paths = [plot_horizon(result, out_dir / "horizon.png", model_label)]
    if result.examples:
        scenes = store.scenes([ex["row"] for ex in result.examples])
        for n, (scene, ex) in enumerate(zip(scenes, result.examples, strict=True)):
            name = f"scenario_{n:03d}_{_safe_name(ex['scenario_id'])}.png"
            paths.append(plot_scenario(scene, ex, out_dir / name, model_label))
    return paths
