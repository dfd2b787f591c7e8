"""Print the Markdown tables of ``docs/results.md`` from the JSON files in ``figures/``.

So the numbers in the document are the numbers the scripts wrote, not retyped ones.

    python experiments/results_tables.py [--out figures]
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402


def ci(c: dict) -> str:
    lo, hi = c["clopper_pearson95"]
    return f"{c['k']}/{c['n']} [{100 * lo:.1f}, {100 * hi:.1f}] %"


def handbuilt(out: Path) -> None:
    d = json.loads((out / "fig3_handbuilt.json").read_text())
    print("| individual | program | corridor: starts survived (s per start) | large: starts survived (s per start) | paper |")
    print("|---|---|---|---|---|")
    for r in d["individuals"]:
        cells = []
        for w in ("corridor", "large"):
            x = r["worlds"][w]
            n = sum(v == "time_limit" for v in x["reason"])
            cells.append(f"{n}/5 ({', '.join(f'{t:.0f}' for t in x['survival_s'])})")
        print(f"| {r['label']} | `{r['program']}` | {cells[0]} | {cells[1]} | {r['paper_outcome'] or '-'} |")
    print()
    print("| variant | sonar rays per sonar | corridor: starts survived | large: starts survived | large: how each start ended |")
    print("|---|---|---|---|---|")
    for r in d["sensitivity"]:
        print(f"| {r['individual']} | {r['sonar_rays']} | {r['corridor']['survived_starts']}/5 | "
              f"{r['large']['survived_starts']}/5 | {', '.join(r['large']['reason'])} |")
    print()


def fig6(out: Path) -> None:
    d = json.loads((out / "fig6_cubed_large.json").read_text())
    b = d["best"]
    t = b["turning_per_start"][:3]
    print(f"- seed {b['seed']}, found in generation {b['generation_found']}; size {b['size']} nodes (paper 131), "
          f"depth {b['depth']}; raw {b['raw']:.4f}, adjusted {b['adjusted']:.4f}")
    print(f"- fitness cases: survival {', '.join(f'{s:.0f}' for s in b['survival_s'])} s, "
          f"R_s {', '.join(f'{r:.3f}' for r in b['rs'])}; successful (strict): {b['success_strict']}")
    a5 = b["all_5_starts"]
    print(f"- all 5 start poses: survival {', '.join(f'{s:.0f}' for s in a5['survival_s'])} s ({', '.join(a5['reason'])})")
    print(f"- turning in the fitness cases: left {100 * sum(x['left'] for x in t) / 3:.0f} %, "
          f"straight {100 * sum(x['straight'] for x in t) / 3:.0f} %, right {100 * sum(x['right'] for x in t) / 3:.0f} % "
          f"of the control periods; {b['switches_per_min_fitness_cases']:.0f} left/right switches per minute")
    print(f"- run wall time {d['wall_s']:.0f} s; code {d.get('code_fingerprint', '?')}")
    print()


def fig7(out: Path) -> None:
    d = json.loads((out / "fig7.json").read_text())
    print("| fitness cases | runs | best-of-run successful (strict) | paper | Fisher p vs paper | "
          "best-of-run survived (spec) | any individual successful (strict) | best-of-run strict on all 5 starts |")
    print("|---|---|---|---|---|---|---|---|")
    for k in ("1", "2", "3"):
        t = d["table"][k]
        s = t["best_success_strict"]
        p = f"{s['paper_k']}/20 [{100 * s['paper_clopper_pearson95'][0]:.1f}, {100 * s['paper_clopper_pearson95'][1]:.1f}] %" \
            if "paper_k" in s else "-"
        print(f"| {k} | {t['runs']} | {ci(s)} | {p} | {s.get('fisher_p_vs_paper', float('nan')):.3g} | "
              f"{ci(t['best_success'])} | {ci(t['any_individual_success_strict'])} | "
              f"{ci(t['best_success_strict_all_5_starts'])} |")
    print()
    print("| fitness cases | seeds | best raw per run | size per run | wall s per run |")
    print("|---|---|---|---|---|")
    for k in ("1", "2", "3"):
        t = d["table"][k]
        print(f"| {k} | {', '.join(map(str, t['seeds']))} | {', '.join(f'{x:.3f}' for x in t['best_raw'])} | "
              f"{', '.join(map(str, t['best_size']))} | {', '.join(f'{x:.0f}' for x in t['wall_s'])} |")
    print()
    print("| the paper's best (IFLTE FR FL TL TR) | raw | adjusted | survival (s) | R_s | successful (strict) |")
    print("|---|---|---|---|---|---|")
    for k, v in d["paper_best_individual"].items():
        print(f"| {k} | {v['raw']:.4f} | {v['adjusted']:.4f} | {', '.join(f'{s:.0f}' for s in v['survival_s'])} | "
              f"{', '.join(f'{r:.3f}' for r in v['rs'])} | {v['success_strict']} |")
    br = d["best_run_3_cases"]
    if br:
        print()
        print(f"Best 3-case run: seed {br['seed']}, raw {br['best']['raw']:.4f}, size {br['best']['size']}: "
              f"`{br['program'][:300]}`")
    print()


def fig10(out: Path) -> None:
    d = json.loads((out / "fig10_random_sampling.json").read_text())
    print("| sample | individuals | survived every case (spec) | ... and not circling (strict) | paper | Fisher p (strict vs paper) |")
    print("|---|---|---|---|---|---|")
    for key, label, paper in (("first_seed", "first seed", "0/3750"), ("all_seeds", "all seeds", "1/75000")):
        x = d[key]
        print(f"| {label} | {x['n']} | {ci(x['success'])} | {ci(x['success_strict'])} | {paper} | "
              f"{x['success_strict']['fisher_p_vs_paper']:.3g} |")
    print()
    print("| R_s threshold | " + " | ".join(d["all_seeds"]["strict_at_threshold"]) + " |")
    print("|---|" + "---|" * len(d["all_seeds"]["strict_at_threshold"]))
    print("| survivors with R_s <= threshold in every case | " +
          " | ".join(str(v) for v in d["all_seeds"]["strict_at_threshold"].values()) + " |")
    print()
    b = d["best"]
    print(f"Best random individual: seed {b['seed']}, size {b['size']}, raw {b['raw']:.4f}, survival "
          f"{', '.join(f'{s:.0f}' for s in b['survival_s'])} s, R_s {', '.join(f'{r:.3f}' for r in b['rs'])}; "
          f"{d['individuals_per_second']:.0f} individuals per second of wall time per worker; seeds {d['seeds'][0]}..{d['seeds'][-1]}")
    print()


def timing(out: Path) -> None:
    """CPU seconds per GP run from the run caches (wall time depends on the machine's load)."""
    import numpy as np
    rows = []
    for sub, label in (("fig7", "Fig. 7 run"), ("fig6", "Fig. 6 run")):
        runs = [json.loads(f.read_text()) for f in sorted((out / "runs" / sub).glob("*.json"))]
        for k in sorted({r["job"]["cases"] for r in runs}):
            cpu = [r["cpu_s"] for r in runs if r["job"]["cases"] == k and "cpu_s" in r]
            wall = [r["wall_s"] for r in runs if r["job"]["cases"] == k]
            if wall:
                rows.append((f"{label}, {k} case(s)", len(wall), np.median(cpu) if cpu else float("nan"),
                             np.sum(cpu) if cpu else float("nan"), np.median(wall)))
    print("| job | runs measured | median CPU s | total CPU s | median wall s (loaded machine) |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]:.0f} | {r[3]:.0f} | {r[4]:.0f} |")
    print()


def main(argv=None) -> int:
    out = Path(argv[0]) if argv else C.FIGURES
    for f in (handbuilt, fig6, fig7, fig10, timing):
        print(f"### {f.__name__}\n")
        try:
            f(out)
        except FileNotFoundError as exc:
            print(f"(missing: {exc.filename})\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
