"""Evaluation outputs: summary.json, episodes.jsonl, the viewpoint-grid heatmap (grid.png) and the rerun log."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bindgen.errors import ShapeError
from bindgen.outdir import atomic_write, json_safe, write_text_atomic
from bindgen.randomize import (
    GRID_SIZE,
    grid_viewpoints,
)
from bindgen.types import SceneTask
from policy.evaluate.config import EvalResult


def write_summary(result: EvalResult, out_dir: str | Path) -> dict[str, Path]:
    """Writes summary.json, episodes.jsonl and, for the viewpoint grid, grid.png into `out_dir`.

    Each file is written to a temp file and renamed into place. summary.json holds the summary, the
    configuration and, for the grid, `grid_progress` (14 x 14, null for empty cells) with the axes.

    Returns:
        name -> path of every file written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = {"summary": result.summary, "config": result.config.to_dict()}
    paths = {}
    if result.grid is not None:
        az, el = grid_axes(result.config.scene)
        doc["grid"] = {"progress": result.grid.round(3).tolist(), "count": result.grid_count.tolist(),
                       "azimuth_deg": az.tolist(), "elevation_deg": el.tolist(),
                       "index": "[elevation row][azimuth column]"}
        paths["grid.png"] = out / "grid.png"
        write_heatmap(result.grid, paths["grid.png"], az, el,
                      title=f"{result.summary['policy']}: progress over the viewpoint grid "
                            f"(mean {result.summary['mean_progress']:.1f})")
    paths["episodes.jsonl"] = out / "episodes.jsonl"
    write_text_atomic(paths["episodes.jsonl"], "".join(json.dumps(json_safe(r)) + "\n" for r in result.episodes()))
    paths["summary.json"] = out / "summary.json"
    write_text_atomic(paths["summary.json"], json.dumps(json_safe(doc), indent=1) + "\n")
    return paths


def grid_axes(scene: str) -> tuple[np.ndarray, np.ndarray]:
    """(azimuth (14,) [deg] absolute, elevation (14,) [deg]) of the grid's columns and rows for a scene."""
    from scenes import get_scene

    az, el = grid_viewpoints()
    return get_scene(scene).cameras.azimuth_deg + az[:GRID_SIZE], el[::GRID_SIZE]


def write_heatmap(grid: np.ndarray, path: str | Path, azimuth_deg: np.ndarray, elevation_deg: np.ndarray,
                  title: str = "progress") -> Path:
    """A heatmap PNG of a (rows, cols) progress grid, elevation up the rows, azimuth along the columns.

    Args:
        grid: (n_el, n_az) values in [0, 100] (NaN: not evaluated, drawn blank with a dash).
        path: Output .png (written atomically).
        azimuth_deg: (n_az,) column labels [deg].
        elevation_deg: (n_el,) row labels [deg].
        title: Figure title.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    g = np.asarray(grid, np.float64)
    if g.shape != (len(elevation_deg), len(azimuth_deg)):
        raise ShapeError(f"grid must be (len(elevation_deg), len(azimuth_deg)) = "
                         f"{(len(elevation_deg), len(azimuth_deg))}, got {g.shape}")
    fig = Figure(figsize=(1.0 + 0.62 * g.shape[1], 1.2 + 0.5 * g.shape[0]), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    im = ax.imshow(np.ma.masked_invalid(g), origin="lower", cmap="viridis", vmin=0.0, vmax=100.0, aspect="auto")
    for r in range(g.shape[0]):
        for c in range(g.shape[1]):
            v = g[r, c]
            text, color = ("-", "gray") if not np.isfinite(v) else (f"{v:.0f}", "black" if v > 60 else "white")
            ax.text(c, r, text, ha="center", va="center", fontsize=7, color=color)
    ax.set_xticks(range(g.shape[1]), [f"{a:.0f}" for a in azimuth_deg], fontsize=7)
    ax.set_yticks(range(g.shape[0]), [f"{e:.0f}" for e in elevation_deg], fontsize=7)
    ax.set_xlabel("camera azimuth [deg]")
    ax.set_ylabel("camera elevation [deg]")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, label="progress", fraction=0.04)
    fig.tight_layout()
    path = Path(path)
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    return path


def write_rerun(path: str, task: SceneTask, logged: list) -> Path:
    """Logs the recorded episodes, their predicted chunks and candidate clouds to `path` (atomic)."""
    from bindgen.viz import _write_rrd, episode_from_rollout, log_candidates, log_episode, log_trajectory

    def fill(rec):
        for rollout, params, outcome, preds in logged:
            for b in range(len(rollout)):
                ent = log_episode(rec, episode_from_rollout(task, rollout, b, outcome), int(params.index[b]))
                for f, pos, cand, probs in preds:
                    if np.isnan(pos[b]).all():  # servo: this episode did not predict at frame f
                        continue
                    log_trajectory("chunk", pos[b], f, entity_prefix=f"{ent}/policy/predicted", recording=rec)
                    if cand is not None:
                        log_candidates(cand[b], probs[b], f, entity=f"{ent}/policy/candidates", recording=rec)

    return _write_rrd(path, f"bindgen_eval_{task.name}", fill)
