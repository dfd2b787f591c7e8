"""Report of a diagnosis: a Markdown page with figures, and a one-paragraph summary.

Figures: the sonar residual map over the environment, the residual against
incidence angle and range, the per-part gap bars, logged against simulated
paths (nominal and corrected), and the before/after levels.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def summary(doc: dict) -> str:
    """A few lines for the terminal."""
    lines = [f"verdict: {doc['verdict']}"]
    for e in doc["effects"]:
        vals = ", ".join(f"{k}={v:g} +- {doc_unc:g}" for (k, v), doc_unc in
                         zip(e["values"].items(), e["uncertainty"].values()))
        share = e.get("behaviour_gap_explained_heldout")
        lines.append(f"  {e.get('rank', '-')}. {e['name']} ({e['part']}): {vals}"
                     + ("" if share is None else f"; explains {100 * share:.0f} % of the held-out behavioural gap"))
    if doc["ambiguous_with"]:
        lines.append(f"  cannot be told apart from: {', '.join(doc['ambiguous_with'])}")
        for x in doc["separating_experiment"]:
            lines.append(f"  experiment: {x}")
    for name, p in doc["parts"].items():
        best = p["explanation"]["spec"] if p["explanation"] else "-"
        clear = "clear" if p.get("statistically_clear") else "not clear"
        mat = (p.get("material") or {}).get("material")
        lines.append(f"  {name:9s} gap {p['gap_nats_per_item']:+.4f} nats/item, {clear}, "
                     f"{'material' if mat else 'not material' if mat is not None else 'nuisance'} "
                     f"({p['status']}; best: {best})")
    bm = doc.get("baseline_mismatch", {}).get("per_part", {})
    s = bm.get("sensing") or {}
    if "sonar_mean_abs_m" in s:
        lines.append(f"  baseline mismatch (sensing, after {s.get('model') or 'nominal'}): mean |residual| "
                     f"{100 * s['sonar_mean_abs_m']:.1f} cm, decision flips {100 * s['excess_flip_share']:+.1f} % "
                     f"beyond pose noise, {'material' if s['material'] else 'not material'}")
    lv = doc["closure"]["levels"]
    for k in ("survival_gap_s", "fitness_gap", "path_distance_m", "sonar_mean_abs_m", "motion_rms_heading_rad"):
        if k in lv:
            red = lv[k]["reduction"]
            lines.append(f"  held-out {k}: {lv[k]['before']:.4g} -> {lv[k]['after']:.4g}"
                         + ("" if red is None else f" ({100 * red:+.0f} % reduction)"))
    from .learn import summary_lines
    lines.extend(summary_lines(doc))
    for w in doc["warnings"]:
        lines.append(f"  warning: {w}")
    lines.append(f"  ({doc['logs']['n']} logs, {doc['logs']['steps']} steps, poses from {doc['pose_source']}, "
                 f"{doc['elapsed_s']} s)")
    return "\n".join(lines)


def write(diag, out_dir: str | Path) -> Path:
    """Write ``report.md``, ``diagnosis.json`` and the figures into ``out_dir``."""
    from .. import plot
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc, ls = diag.doc, diag.ls
    (out / "diagnosis.json").write_text(json.dumps({"schema": 1, **doc}, indent=1, default=float) + "\n")
    plt = plot.plt
    figs = []

    # 1. residual map
    where = doc["where"]["sensing"]
    fig, ax = plt.subplots(figsize=(9, 3.2))
    plot.draw_world(ax, ls.world, start_poses=False)
    pl = where["place"]
    grid = np.array([[np.nan if v is None else v for v in row] for row in pl["mean_abs_m"]], dtype=float)
    ny, nx = grid.shape
    im = ax.imshow(grid, origin="lower", extent=(pl["x0"], pl["x0"] + nx * pl["cell_m"], pl["y0"],
                                                pl["y0"] + ny * pl["cell_m"]), cmap="magma_r", alpha=0.8, zorder=1)
    fig.colorbar(im, ax=ax, label="mean |sonar residual| (m)")
    ax.set_title("Where: sonar residual (logged - nominal simulator) by robot position")
    figs.append(("residual_map.png", "Sonar residual over the environment", plot.save(fig, out / "residual_map.png")))

    # 2. residual against incidence and range
    fig, axs = plt.subplots(1, 2, figsize=(9, 3.2))
    inc = where.get("per_incidence", [])
    axs[0].bar([b["incidence_deg"][0] + 5 for b in inc], [b["mean_abs_m"] or 0 for b in inc], width=8)
    axs[0].set_xlabel("incidence angle of the sonar axis (deg)")
    axs[0].set_ylabel("mean |residual| (m)")
    rng = where["per_range"]
    axs[1].bar([f"{b['range_m'][0]:g}-{b['range_m'][1]:g}" for b in rng], [b["mean_abs_m"] or 0 for b in rng])
    axs[1].set_xlabel("simulated reading (m)")
    axs[1].tick_params(axis="x", labelrotation=45)
    fig.suptitle("Sonar residual against incidence angle and range")
    fig.tight_layout()
    figs.append(("residual_incidence_range.png", "Residual against incidence and range",
                 plot.save(fig, out / "residual_incidence_range.png")))

    # 3. per-part gap bars
    fig, ax = plt.subplots(figsize=(6, 3))
    names = list(doc["parts"])
    gap = [doc["parts"][n]["gap_nats_per_item"] for n in names]
    ax.bar(names, gap, color=["tab:red" if doc["parts"][n]["has_gap"] else "0.6" for n in names])
    ax.axhline(0, color="k", lw=0.6)
    ax.set_ylabel("gap above noise floor (nats / item)")
    ax.set_title("Where: gap by part of the loop (red: above the floor)")
    figs.append(("gap_by_part.png", "Gap by part", plot.save(fig, out / "gap_by_part.png")))

    # 4. paths: logged vs nominal vs corrected (held-out)
    if diag.beh_before is not None:
        k = min(4, len(diag.held))
        fig, axs = plt.subplots(k, 1, figsize=(9, 2.6 * k), squeeze=False)
        for q in range(k):
            j = diag.held[q]
            ax = axs[q, 0]
            plot.draw_world(ax, ls.world, start_poses=False)
            lp = ls.poses[ls.starts[j]:ls.starts[j + 1]]
            ax.plot(lp[:, 0], lp[:, 1], color="black", lw=1.2, label="log")
            ax.plot(*diag.beh_before.sim_paths[q][:, :2].T, color="tab:orange", lw=0.8, label="nominal sim")
            if diag.beh_after is not None and diag.effects:
                ax.plot(*diag.beh_after.sim_paths[q][:, :2].T, color="tab:blue", lw=0.8, ls="--",
                        label="corrected sim")
            pt = diag.beh_before.part_place[q]
            if np.isfinite(pt[0]):
                ax.plot(pt[0], pt[1], "r*", ms=10, label="paths part (nominal)")
            ax.set_title(ls.names[j], fontsize=8)
            ax.legend(fontsize=6, loc="upper right")
        fig.tight_layout()
        figs.append(("paths.png", "Logged and simulated paths (held-out runs)", plot.save(fig, out / "paths.png")))

    # 5. before / after
    lv = doc["closure"]["levels"]
    keys = [k for k in lv if k != "rank_correlation" and lv[k]["before"]]
    fig, ax = plt.subplots(figsize=(8, 3.2))
    x = np.arange(len(keys))
    ax.bar(x - 0.2, [1.0] * len(keys), 0.4, label="nominal", color="tab:orange")
    ax.bar(x + 0.2, [lv[k]["after"] / lv[k]["before"] for k in keys], 0.4, label="corrected", color="tab:blue")
    ax.set_xticks(x, keys, rotation=35, ha="right", fontsize=7)
    ax.set_ylabel("gap relative to nominal")
    ax.set_title(f"How far: held-out gap after adding {doc['spec']}", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    figs.append(("before_after.png", "Before and after", plot.save(fig, out / "before_after.png")))

    md = [f"# Gap diagnosis: {doc['verdict']}", "",
          f"{doc['logs']['n']} run logs ({doc['logs']['steps']} steps) in environment "
          f"`{doc['environment']['name']}`; poses from **{doc['pose_source']}**; held-out split by "
          f"{doc['logs']['split_by']} ({len(doc['logs']['heldout'])} held out). Took {doc['elapsed_s']} s.", "",
          "```", summary(doc), "```", "", "## Which: candidates per part (ranked on held-out runs)", ""]
    for name, p in doc["parts"].items():
        md.append(f"### {name}: {p['status']} (gap {p['gap_nats_per_item']:+.4f} nats/item, z = {p['gap_z']:.1f})")
        if p["candidates"]:
            md += ["", "| candidate | share explained (held-out) | likelihood gain (nats) |", "|---|---|---|"]
            md += [f"| `{c['spec']}` | {c['share_explained_heldout']:.3f} | {c['nll_gain_heldout_nats']:.1f} |"
                   for c in p["candidates"]]
        md.append("")
    md += ["## How far: held-out levels before and after", "", "| level | nominal | corrected | reduction |",
           "|---|---|---|---|"]
    for k, v in lv.items():
        red = "" if v["reduction"] is None else f"{100 * v['reduction']:.0f} %"
        f = (lambda z: "-" if z is None else f"{z:.4g}")
        md.append(f"| {k} | {f(v['before'])} | {f(v['after'])} | {red} |")
    md += ["", "## Where", "", f"Decision: {doc['where']['decision']['mismatches']} of "
           f"{doc['where']['decision']['steps']} steps differ ({doc['where']['decision']['note']}).", "",
           f"Actuation: command-to-response lag at peak correlation {doc['where']['actuation']['lag_steps']} periods.",
           "", f"Pose source: {json.dumps(doc['pose_source_cost'])}", ""]
    for fname, title, _ in figs:
        md += [f"![{title}]({fname})", ""]
    if doc["warnings"]:
        md += ["## Warnings", ""] + [f"- {w}" for w in doc["warnings"]]
    path = out / "report.md"
    path.write_text("\n".join(md) + "\n")
    return path
