"""A study's tables and figures, made from its cells' records (`cells/*/cell.json`; see `policy.study`): the
per-size (data scaling) and per-curriculum (viewpoint) aggregates over seeds, `results.md` with its stage table
and commands, and the figures (`data_scaling.png`, `viewpoint_heatmaps.png`)."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np


def eval_suffix(protocol: str) -> str:
    """The suffix of an evaluation's name under `protocol`: none for "timed", "-servo" for "servo"."""
    return "" if protocol == "timed" else f"-{protocol}"


def _ms(x) -> tuple[float, float]:
    a = np.asarray(x, dtype=np.float64)
    return float(a.mean()), float(a.std()) if len(a) > 1 else 0.0


def aggregate_data_scaling(records: list[dict], protocol: str = "timed") -> dict:
    """The data-scaling tables of one protocol: in_distribution[policy][demos], ood_object[policy][scene][split],
    ood_viewpoint[policy] (mean and std over seeds)."""
    x = eval_suffix(protocol)
    table: dict = {}
    ood: dict = {}
    for r in records:
        m, res = r["meta"], r["results"]
        if m["split"] == "full":
            table.setdefault(m["policy"], {}).setdefault(m["demos"], []).append(res["full" + x])
        else:
            scene = m.get("scene", "cube")  # cells recorded before ood_scenes ran on the study's scene
            d = ood.setdefault(m["policy"], {}).setdefault(scene, {"left": [], "right": []})
            d["left"].append(res["left" + x])
            d["right"].append(res["right" + x])

    def cell(summaries):
        p = _ms([s["mean_progress"] for s in summaries])
        sr = _ms([100 * s["success_rate"] for s in summaries])
        return {"progress_mean": p[0], "progress_std": p[1], "success_mean": sr[0], "success_std": sr[1],
                "seeds": len(summaries)}

    grid: dict = {}
    for r in records:
        if "grid" + x in r["results"]:
            grid.setdefault(r["meta"]["policy"], []).append(r["results"]["grid" + x])
    return {
        "in_distribution": {pol: {str(n): cell(v) for n, v in sorted(d.items())} for pol, d in table.items()},
        "ood_object": {pol: {sc: {k: cell(v) for k, v in sd.items() if v} for sc, sd in d.items()}
                       for pol, d in ood.items()},
        "ood_viewpoint": {pol: cell(v) for pol, v in grid.items()},
    }


def aggregate_viewpoint(records: list[dict], protocol: str = "timed") -> dict:
    """Per policy and curriculum, one entry per seed: grid, held-out and in-distribution (the fixed training
    camera) progress and success; `full_*` is None for a cell recorded before the in-distribution evaluation."""
    x = eval_suffix(protocol)
    out: dict = {}
    for r in records:
        m = r["meta"]
        g, h, f = r["results"]["grid" + x], r["results"]["heldout" + x], r["results"].get("full" + x)
        out.setdefault(m["policy"], {}).setdefault(m["curriculum"], []).append({
            "grid_progress": g["mean_progress"], "grid_success": 100 * g["success_rate"],
            "heldout_progress": h["mean_progress"], "heldout_success": 100 * h["success_rate"],
            "full_progress": None if f is None else f["mean_progress"],
            "full_success": None if f is None else 100 * f["success_rate"],
            "grid": g.get("grid"), "seed": m["seed"]})
    return out


def _fmt(c: dict) -> str:
    pm, ps, sm = c["progress_mean"], c["progress_std"], c["success_mean"]
    return f"{pm:.0f} ± {ps:.0f} / {sm:.0f}%" if c["seeds"] > 1 else f"{pm:.0f} / {sm:.0f}%"


PAPER_DATA_SCALING = {
    "bind": {3: 44, 5: 100, 20: 98, 30: 95, 40: 100, 50: 100, 60: 86, 70: 100},
    "act": {3: 14, 5: 24, 20: 29, 30: 21, 40: 31, 50: 27, 60: 32, 70: 36},
    "motion_tracks": {3: 4, 5: 4, 20: 16, 30: 3, 40: 18, 50: 15, 60: 16, 70: 31},
}
"""The paper's data-efficiency points (its real-robot cup pick-and-place table: score against demos; its sim study
gives no curve), marked on the data-scaling figure for reference."""

PROTOCOL_TITLES = {"timed": "timed protocol (each waypoint at its time, episodes as long as the demos)",
                   "servo": "servo protocol (the BIND reference's: waypoints to 5 mm / 25 ticks, up to 30 s; "
                            "what the paper's numbers compare with)"}


def write_data_scaling(root: Path, aggs: dict[str, dict], records: list[dict], header: str) -> None:
    """results.md (every table once per protocol) and data_scaling.png from `aggs` (protocol -> aggregate)."""
    lines = [header]
    for protocol, agg in aggs.items():
        t = f" — {PROTOCOL_TITLES.get(protocol, protocol)}"
        pols = list(agg["in_distribution"])
        sizes = sorted({int(n) for d in agg["in_distribution"].values() for n in d})
        lines += ["", f"## In distribution: mean progress ± std over seeds / success{t}", "",
                  "| demos | " + " | ".join(pols) + " |", "| ---: |" + " ---: |" * len(pols)]
        for n in sizes:
            row = [(_fmt(agg["in_distribution"][p][str(n)]) if str(n) in agg["in_distribution"][p] else "not run")
                   for p in pols]
            lines.append(f"| {n} | " + " | ".join(row) + " |")
        if agg["ood_object"]:
            lines += ["", f"## OOD object position (trained on `left`, evaluated on the mirrored `right`){t}", "",
                      "| policy | scene | left (in dist.) | right (OOD) |", "| --- | --- | ---: | ---: |"]
            for p, by_scene in agg["ood_object"].items():
                for sc, d in by_scene.items():
                    lines.append(f"| {p} | {sc} | {_fmt(d['left']) if 'left' in d else '-'} | "
                                 f"{_fmt(d['right']) if 'right' in d else '-'} |")
        if agg["ood_viewpoint"]:
            lines += ["", f"## OOD viewpoint (trained on the fixed camera, evaluated on the 196-view grid){t}", "",
                      "| policy | grid |", "| --- | ---: |"]
            lines += [f"| {p} | {_fmt(c)} |" for p, c in agg["ood_viewpoint"].items()]
        lines += _data_scaling_shows(agg, t)
        lines += _stages_md(records, protocol)
    lines += _commands_md(records)
    (root / "results.md").write_text("\n".join(lines) + "\n")
    _plot_data_scaling(root / "data_scaling.png", aggs)


def _data_scaling_shows(agg: dict, title: str) -> list[str]:
    """"What this shows", from the in-distribution aggregate: how many demos each policy needs to reach 90 % of its
    score at the largest size run, BIND's margin over ACT at every size run for both (issue 23's goal: >= 20), and
    BIND from 5 demos against its goal of 80."""
    ind = agg["in_distribution"]
    out = []
    for pol, d in ind.items():
        sizes = sorted(int(n) for n in d)
        if len(sizes) < 2:
            continue
        top = d[str(sizes[-1])]["progress_mean"]
        need = next(n for n in sizes if d[str(n)]["progress_mean"] >= 0.9 * top)
        out.append(f"- {pol}: {top:.0f} at {sizes[-1]} demos; 90 % of it ({0.9 * top:.0f}) first at {need} demos.")
    if "bind" in ind and "act" in ind:
        both = sorted({int(n) for n in ind["bind"]} & {int(n) for n in ind["act"]})
        if both:
            gaps = [(ind["bind"][str(n)]["progress_mean"] - ind["act"][str(n)]["progress_mean"], n) for n in both]
            g, n = min(gaps)
            out.append(f"- BIND - ACT: at least {g:.0f} points at every size run for both (the least at {n} demos; "
                       f"the goal, >= 20: {'met' if g >= 20 else 'missed'}).")
    if "5" in ind.get("bind", {}):
        b5 = ind["bind"]["5"]["progress_mean"]
        out.append(f"- BIND from 5 demos: {b5:.0f} (the goal, >= 80: {'met' if b5 >= 80 else 'missed'}).")
    return ["", f"### What this shows{title}", "", *out] if out else []


def _split_eval(name: str) -> tuple[str, str]:
    """An evaluation's record name -> (its name under the timed protocol, its protocol): "grid-servo" ->
    ("grid", "servo"); the timed protocol's names carry no suffix (`_evals`)."""
    from policy.evaluate import PROTOCOLS

    for p in PROTOCOLS:
        if eval_suffix(p) and name.endswith(eval_suffix(p)):
            return name.removesuffix(eval_suffix(p)), p
    return name, "timed"


def _stages_md(records: list[dict], protocol: str) -> list[str]:
    """Where the episodes end: per cell (seeds pooled) and evaluation of `protocol`, the share of episodes that
    reached each stage of the scene's progress score and the share whose IK fell short of a predicted waypoint
    (`ik_unreachable`), as markdown lines; [] when no evaluation recorded its stages."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in records:
        group = r["name"].replace(f"-s{r['meta'].get('seed')}", "", 1)
        for ev, summ in r["results"].items():
            base, ev_protocol = _split_eval(ev)
            if summ.get("stage_rates") and ev_protocol == protocol:
                groups.setdefault((group, base), []).append(summ)
    if not groups:
        return []
    stages = list(dict.fromkeys(k for ss in groups.values() for s in ss for k in s["stage_rates"]))
    lines = ["", f"### Where the episodes end — {protocol}: share of episodes that reached each stage [%], "
                 "seeds pooled; IK short: episodes whose IK fell short of a predicted waypoint (where recorded, "
                 "their first shortfall in position / rotation / both)", "",
             "| cell | evaluation | seeds | " + " | ".join(stages) + " | IK short |",
             "| --- | --- | ---: |" + " ---: |" * (len(stages) + 1)]
    for (group, ev), ss in groups.items():
        rates = [f"{100 * np.mean([s['stage_rates'][k] for s in ss if k in s['stage_rates']]):.0f}"
                 if any(k in s["stage_rates"] for s in ss) else "-" for k in stages]
        short = f"{100 * np.mean([s.get('ik_unreachable', 0) / max(1, s.get('n', 1)) for s in ss]):.0f}"
        causes = [s["ik_short_cause"] for s in ss if "ik_short_cause" in s]
        if causes and len(causes) == len(ss):  # recorded since 2026-12-21: position / rotation / both [%]
            n = sum(s.get("n", 1) for s in ss)
            short += " (" + " / ".join(f"{100 * sum(c[k] for c in causes) / max(1, n):.0f}"
                                       for k in ("position", "rotation", "both")) + ")"
        lines.append(f"| {group} | {ev} | {len(ss)} | " + " | ".join(rates) + f" | {short} |")
    return lines


def _commands_md(records: list[dict]) -> list[str]:
    """The exact commands of every cell, as markdown lines."""
    return ["", "## Commands", ""] + [
        f"- `{r['name']}`: `{r['commands']['train']}`; "
        + "; ".join(f"`{c}`" for k, c in r["commands"].items() if k != "train") for r in records]


def _plot_data_scaling(path: Path, aggs: dict[str, dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), dpi=110)
    styles = {"timed": "-", "servo": "--"}
    pols = list(dict.fromkeys(p for agg in aggs.values() for p in agg["in_distribution"]))
    for protocol, agg in aggs.items():
        for pol, d in agg["in_distribution"].items():
            n = np.array(sorted(int(k) for k in d))
            color = f"C{pols.index(pol)}"
            for ax, key in zip(axes, ("progress", "success"), strict=True):
                m = np.array([d[str(k)][f"{key}_mean"] for k in n])
                s = np.array([d[str(k)][f"{key}_std"] for k in n])
                ax.plot(n, m, styles.get(protocol, ":"), marker="o", color=color,
                        label=pol if len(aggs) == 1 else f"{pol} ({protocol})")
                ax.fill_between(n, m - s, m + s, alpha=0.15, color=color)
    for pol in pols:
        if pol in PAPER_DATA_SCALING:
            pts = sorted(PAPER_DATA_SCALING[pol].items())
            axes[0].plot([k for k, _ in pts], [v for _, v in pts], "x", color=f"C{pols.index(pol)}", markersize=7,
                         label=f"{pol}, the paper (real-robot cup)")
    for ax, ylabel in zip(axes, ("mean progress (0-100)", "success rate [%]"), strict=True):
        ax.set_xlabel("training demos")
        ax.set_ylabel(ylabel)
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)


def write_viewpoint(root: Path, aggs: dict[str, dict], records: list[dict], header: str) -> None:
    """results.md (the table once per protocol) and viewpoint_heatmaps.png (timed; viewpoint_heatmaps-servo.png)."""
    lines = [header]
    for protocol, agg in aggs.items():
        lines += ["", f"## Mean progress ± std over seeds / success: 196-view grid, held-out random cameras and "
                      f"the training camera — {PROTOCOL_TITLES.get(protocol, protocol)}", "",
                  "| policy | curriculum | seeds | grid mean | held-out mean | in-distribution |",
                  "| --- | --- | ---: | ---: | ---: | ---: |"]
        for pol, d in agg.items():
            for cur, runs in d.items():
                cols = [_fmt_runs(runs, k) for k in ("grid", "heldout", "full")]
                lines.append(f"| {pol} | {cur} | {len(runs)} | " + " | ".join(cols) + " |")
        lines += _viewpoint_shows(agg, f" — {protocol}")
        lines += _stages_md(records, protocol)
    lines += _commands_md(records)
    (root / "results.md").write_text("\n".join(lines) + "\n")
    for protocol, agg in aggs.items():
        _plot_heatmaps(root / f"viewpoint_heatmaps{eval_suffix(protocol)}.png", agg)


def _viewpoint_shows(agg: dict, title: str) -> list[str]:
    """"What this shows", per policy: the curriculum best on the held-out cameras and its margin over `wide`, its grid
    mean against issue 23's goal (>= 75), and its in-distribution progress against the `fixed` cell's."""
    def mean(runs, key):  # over the seeds, as the table's `_fmt_runs`; None where a seed lacks the evaluation
        v = [r[f"{key}_progress"] for r in runs]
        return None if any(x is None for x in v) else _ms(v)[0]

    out = []
    for pol, d in agg.items():
        held = {cur: mean(runs, "heldout") for cur, runs in d.items()}
        best = max(held, key=lambda c: held[c])
        line = f"- {pol}: `{best}` is best on the held-out cameras ({held[best]:.0f}"
        if "wide" in held and best != "wide":
            line += f", {held[best] - held['wide']:+.0f} over `wide`"
        grid = mean(d[best], "grid")
        line += f"); on the grid {grid:.0f} (the goal, >= 75: {'met' if grid >= 75 else 'missed'})"
        full = mean(d[best], "full")
        fixed = mean(d["fixed"], "full") if "fixed" in d else None
        if full is not None and fixed is not None and best != "fixed":
            line += f"; in distribution {full:.0f} against `fixed`'s {fixed:.0f}"
        out.append(line + ".")
    return ["", f"### What this shows{title}", "", *out] if out else []


def _fmt_runs(runs: list[dict], key: str) -> str:
    """`key`_progress / `key`_success over the seeds of one viewpoint row ("not run" where a seed lacks it)."""
    p, s = [r[f"{key}_progress"] for r in runs], [r[f"{key}_success"] for r in runs]
    if any(x is None for x in p):
        return "not run"
    pm, sm = _ms(p), _ms(s)
    return _fmt({"progress_mean": pm[0], "progress_std": pm[1], "success_mean": sm[0], "seeds": len(runs)})


def _plot_heatmaps(path: Path, agg: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bindgen.randomize import GRID_AZIMUTH_DEG, GRID_ELEVATION_DEG

    rows = [(pol, cur, runs) for pol, d in agg.items() for cur, runs in d.items() if runs[0].get("grid")]
    if not rows:
        return
    pols = list(dict.fromkeys(r[0] for r in rows))
    curs = list(dict.fromkeys(r[1] for r in rows))
    fig, axes = plt.subplots(len(pols), len(curs), figsize=(3.2 * len(curs), 3.0 * len(pols)), dpi=100,
                             squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for pol, cur, runs in rows:
        ax = axes[pols.index(pol), curs.index(cur)]
        ax.axis("on")
        with warnings.catch_warnings():  # cells no run visited stay NaN (blank)
            warnings.simplefilter("ignore", RuntimeWarning)
            g = np.nanmean([np.array([[np.nan if x is None else x for x in row] for row in r["grid"]], dtype=float)
                            for r in runs], axis=0)
        im = ax.imshow(g, origin="lower", vmin=0, vmax=100, cmap="viridis", aspect="auto",
                       extent=[*GRID_AZIMUTH_DEG, *GRID_ELEVATION_DEG])
        ax.set_title(f"{pol} / {cur}: {np.nanmean(g):.0f}", fontsize=9)
        ax.set_xlabel("azimuth offset [deg]", fontsize=8)
        ax.set_ylabel("elevation [deg]", fontsize=8)
    fig.colorbar(im, ax=axes, shrink=0.8, label="progress")
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
