"""Blind validation of the gap diagnosis (docs/gap.md).

Many pseudo-realities are drawn blind - every library effect alone at several
magnitudes, pairs of effects, a null pseudo-reality, and sonar cross-talk
(outside the library) - recorded with :func:`gprobot.gap.recorder.record`
(truth sealed in a separate file), diagnosed from the logs alone, and only
then scored against the unsealed truth: confusion matrix, top-1 accuracy,
detectability threshold, magnitude error, false alarms on the null, the share
of out-of-library cases called *unexplained*, gap closure on held-out runs,
and (full mode) the transfer test: controllers evolved in the corrected
simulator against the nominal one, tested in the pseudo-reality.

Three generators of pseudo-realities (``--generator``): ``gprobot`` (its own
simulator with hidden effects, :func:`gprobot.gap.recorder.record`),
``foreign`` (physics written apart from gprobot/sim, :func:`gprobot.foreign.generate`;
its null differs from the nominal simulator in details only) and ``bridge``
(logs written by the B21 bridge driving the emulator in lockstep,
:func:`gprobot.gap.recorder.record_bridge`, odometry poses as on the robot).

    python experiments/gap_blind_validation.py --generator both        # full, gprobot + foreign
    python experiments/gap_blind_validation.py --generator both --small  # a smaller honest sample
    python experiments/gap_blind_validation.py --generator bridge      # end to end through the bridge
    python experiments/gap_blind_validation.py --quick                 # CI smoke (< 60 s)
    python experiments/gap_blind_validation.py --generator foreign --cases 10,15 --no-transfer
                                          # some cases of the full plan (*_cases.json, per-case closure)

The cases (record + diagnose each) are independent tasks on Dask (:mod:`gprobot.runner`,
``--workers``/``--scheduler``, docs/cluster.md), each seeded by its case and cached one
file under ``--cache``, so an interrupted validation resumes where it was.

Results: ``OUT/results[_foreign|_bridge][_quick].json`` and figures with the same
suffix in ``OUT`` (default docs/gap/); ``--quick`` never overwrites the full results.
A null is *clean* when no effect is named and the verdict is not *unexplained*.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gprobot.gap import closure, diagnosis, recorder, truth  # noqa: E402  (the scorer may read the truth)
from gprobot.sim import effects as fx  # noqa: E402

PROGS = ["(IFLTE FR FL TL TR)",
         "(IFLTE FM MSD (IFLTE FR FL TL TR) (IFLTE BR EDG TR (IFLTE FR EDG TL RHALT)))",
         "(IFLTE FL EDG TR (IFLTE FR EDG TL RHALT))",
         "(IFLTE BL FL FL TL)"]
LEVELS = (0.1, 0.5, 0.9)
#: weak magnitudes below the blind draws, to bracket each effect's detectability threshold
SWEEP = {
    "specular": ("specular:critical_deg=80", "specular:critical_deg=65"),
    "beam": ("beam:half_deg=16", "beam:half_deg=13.5"),
    "noise": ("noise:sigma_m=0.0005,rel=0", "noise:sigma_m=0.002,rel=0"),
    "ring": ("ring:period_s=0.15",),
    "blind": ("blind:min_m=0.08", "blind:min_m=0.13"),
    "latency": ("latency:latency_s=0.04", "latency:latency_s=0.1"),
    "turn_gain": ("turn_gain:gain=1.003", "turn_gain:gain=1.01"),
    "speed": ("speed:scale=1.003", "speed:scale=1.01"),
    "accel": ("accel:rot_rps2=20", "accel:rot_rps2=8"),
    "odometry": ("odometry:distance=0.002,heading=0", "odometry:distance=0.006,heading=0"),
}


def strength(e) -> float:
    """How far an effect is from nominal (per-effect scale, for ordering only)."""
    m = e.magnitudes()
    return {"specular": lambda: 90.0 - m["critical_deg"], "beam": lambda: abs(m["half_deg"] - 15.0),
            "noise": lambda: m["sigma_m"] + m["rel"], "ring": lambda: m["period_s"],
            "blind": lambda: m["min_m"], "latency": lambda: m["latency_s"],
            "turn_gain": lambda: abs(m["gain"] - 1.0), "speed": lambda: abs(m["scale"] - 1.0) + m["decay_per_min"],
            "accel": lambda: 1.0 / max(m["rot_rps2"], 1e-9) + (1.0 / m["trans_mps2"] if m["trans_mps2"] else 0.0),
            "odometry": lambda: abs(m["distance"]) + abs(m["heading"])}[e.name]()


def plan(quick: bool, seed: int, small: bool = False) -> list[dict]:
    """The pseudo-realities: (kind, effects), drawn from seeds the diagnosis never sees."""
    rng = np.random.default_rng([seed, 99])
    cases = []
    lib = list(recorder.BLIND_LIBRARY)
    singles = ["latency", "specular", "speed"] if quick else lib
    levels = (0.7,) if quick else (0.9,) if small else LEVELS
    for name in singles:
        for lv in levels:
            cases.append({"kind": "single", "effects": (recorder.draw_effect(name, rng, lv),), "level": lv})
        if not quick and not small:
            for spec in SWEEP[name]:
                cases.append({"kind": "single", "effects": fx.parse_spec(spec), "level": None})
    n_null, n_pair, n_out = (1, 1, 1) if quick else (4, 3, 3) if small else (8, 8, 5)
    for i in range(n_null):
        cases.append({"kind": "null", "effects": recorder.draw_blind(seed * 1000 + i, "null")[1]})
    for i in range(n_pair):
        cases.append({"kind": "pair", "effects": recorder.draw_blind(seed * 1000 + 100 + i, "pair")[1]})
    for i in range(n_out):
        cases.append({"kind": "outside", "effects": recorder.draw_blind(seed * 1000 + 200 + i, "outside")[1]})
    return cases


def foreign_plan(quick: bool, seed: int, small: bool = False) -> list[dict]:
    """Foreign pseudo-realities, drawn by :func:`gprobot.foreign.draw_case` (its own
    magnitudes and forms: soft specular loss, ring groups, ...); the null is its null."""
    from gprobot.foreign import draw_case
    n = {"null": 1, "single": 3, "pair": 1, "outside": 1} if quick else \
        {"null": 6, "single": 14, "pair": 3, "outside": 5} if small else \
        {"null": 10, "single": 36, "pair": 8, "outside": 10}
    cases = []
    for kind, k in n.items():
        for i in range(k):
            _, spec = draw_case(seed * 10000 + 1000 * list(n).index(kind) + i, kind)
            cases.append({"kind": kind, "spec": spec})
    return cases


def bridge_plan(quick: bool, seed: int, small: bool = False) -> list[dict]:
    """End to end: the emulator carries the effect, the bridge writes the logs."""
    specs = [("null", "none", None), ("null", "none", (0.005, 0.005)),
             ("single", "latency:latency_s=0.5", None), ("single", "turn_gain:gain=0.8", None),
             ("single", "specular:critical_deg=30,multipath=1", (0.005, 0.005)),
             ("single", "blind:min_m=0.4", None)]
    if quick:
        specs = specs[:1] + specs[2:3]
    elif small:
        specs = specs[:3] + specs[4:5]
    return [{"kind": k, "spec": s, "tracker": t} for k, s, t in specs]


def _spec_effects(spec: str) -> list[dict]:
    """``name:p=v,...;name2:...`` -> [{"name", params...}] (any generator's parameters)."""
    out = []
    for part in spec.replace("+", ";").split(";"):
        part = part.strip()
        if not part or part == "none":
            continue
        name, _, args = part.partition(":")
        d = {"name": name}
        for kv in filter(None, args.split(",")):
            k, _, v = kv.partition("=")
            d[k] = float(v)
        out.append(d)
    return out


def _library_effect(d: dict):
    """The gprobot library effect nearest a truth entry (its library parameters only)."""
    import dataclasses as dc
    cls = fx.EFFECTS[d["name"]]
    kw = {f.name: (int(d[f.name]) if f.type in (int, "int") else d[f.name]) for f in dc.fields(cls) if f.name in d}
    return cls(**kw)


def run_case(i: int, case: dict, tmp: Path, runs: int, T: float, seed: int, generator: str = "gprobot") -> dict:
    logs = tmp / f"case{i:03d}"
    sealed = tmp / f"case{i:03d}.truth.json"
    extra = {"kind": case["kind"], "level": case.get("level")}
    if generator == "gprobot":
        if case["kind"] == "single":
            extra["strength"] = strength(case["effects"][0])
        recorder.record(PROGS, case["effects"], runs, logs, seed=seed * 1000 + i, time_limit_s=T,
                        truth_path=sealed, truth_extra=extra)
    elif generator == "foreign":
        from gprobot.foreign import generate
        eff = _spec_effects(case["spec"])
        if case["kind"] == "single":
            extra["strength"] = strength(_library_effect(eff[0]))
        generate(PROGS, case["spec"], runs, logs, seed=seed * 1000 + i, time_limit_s=T, truth_path=sealed,
                 truth_extra=extra)
    else:
        eff = _spec_effects(case["spec"])
        if case["kind"] == "single":
            extra["strength"] = strength(_library_effect(eff[0]))
        extra["tracker"] = case["tracker"] is not None
        recorder.record_bridge(PROGS[:2], case["spec"], runs, logs, seed=seed * 1000 + i,
                               tracker_sigma=case["tracker"], time_limit_s=T, truth_path=sealed, truth_extra=extra)
    t = time.perf_counter()
    doc = diagnosis.diagnose([logs], seed=seed).doc          # the diagnosis sees the logs only
    dt = time.perf_counter() - t
    tr = truth.unseal(sealed)                                # ... and only now the scorer looks
    tr.setdefault("kind", case["kind"])
    if generator != "gprobot" and tr.get("effect_list") is None:
        tr["effect_list"] = _spec_effects(case["spec"])
    return {"case": i, "generator": generator, "truth": tr, "verdict": doc["verdict"], "effects": doc["effects"],
            "ambiguous_with": doc["ambiguous_with"], "spec": doc["spec"],
            "parts": {k: {"has_gap": v["has_gap"], "status": v["status"], "gap_z": v["gap_z"],
                          "statistically_clear": v["statistically_clear"],
                          "best": None if not v["candidates"] else v["candidates"][0]["effects"],
                          "form": (v["explanation"] or {}).get("form")}
                      for k, v in doc["parts"].items()},
            "baseline_mismatch": {k: None if not isinstance(v, dict) else
                                  {kk: vv for kk, vv in v.items() if kk not in ("flips", "terms", "per_run_fit")}
                                  for k, v in doc["baseline_mismatch"]["per_part"].items()},
            "closure": doc["closure"]["levels"], "elapsed_s": dt, "steps": doc["logs"]["steps"]}


PLANS = {"gprobot": plan, "foreign": foreign_plan, "bridge": bridge_plan}


def _case_spec(case: dict) -> str:
    return case["spec"] if "spec" in case else fx.format_spec(case["effects"])


def case_tasks(generator: str, quick: bool, seed: int, small: bool, runs: int, T: float) -> list[dict]:
    """One runner task per pseudo-reality: the plan's settings and the case's index (the case
    is seeded by them alone, as in the serial loop), with its spec for the cache's sake."""
    cases = PLANS[generator](quick, seed, small)
    return [{"generator": generator, "quick": quick, "small": small, "seed": seed, "runs": runs,
             "time_limit_s": T, "case": i, "spec": _case_spec(c)} for i, c in enumerate(cases)]


def case_task(t: dict) -> dict:
    """What a runner worker does with one case: draw the plan again, record and diagnose case
    ``t["case"]`` in a temporary folder of its own."""
    c = PLANS[t["generator"]](t["quick"], t["seed"], t["small"])[t["case"]]
    if _case_spec(c) != t["spec"]:
        raise ValueError(f"case {t['case']} of the plan is {_case_spec(c)!r}, not the task's {t['spec']!r}")
    with tempfile.TemporaryDirectory() as tmp:
        r = run_case(t["case"], c, Path(tmp), t["runs"], t["time_limit_s"], t["seed"], t["generator"])
    # as the results file writes it (numpy scalars as floats), so a case read back from the
    # cache is the same as one just run
    return json.loads(json.dumps(r, default=float))


def _found(r: dict) -> list:
    """The effects named, less the known timing of the loop that wrote the logs (the bridge's
    sonar lag, ``truth["timing_effects"]``): that is the base's, named for what it is."""
    known = set(r["truth"].get("timing_effects") or ())
    return [e for e in r["effects"] if e.get("spec") not in known]


def top1(r: dict) -> str:
    if _found(r):
        return _found(r)[0]["name"]
    gapped = [p for p in r["parts"].values() if p["has_gap"] and p["best"]]
    if r["verdict"] == "none" or not gapped:
        return "none"
    return "unexplained:" + max(gapped, key=lambda p: p["gap_z"])["best"][0]


def null_clean(r: dict) -> bool:
    """A null is clean when no effect is named (but the known timing of the loop that wrote
    the logs) and the verdict is not *unexplained*."""
    return not _found(r) and r["verdict"] != "unexplained"


def magnitude_ok(fitted: dict, true: dict) -> dict:
    out = {}
    for p, v in fitted["values"].items():
        t = true.get(p)
        if t is None:
            continue
        u = fitted["uncertainty"][p]
        rel = abs(v - t) / abs(t) if t != 0 else None
        # a parameter whose truth is 0 (off) has no relative error: it counts for 2 sigma only
        out[p] = {"true": t, "fitted": v, "sigma": u, "rel_error": rel,
                  "within_10pct": None if rel is None else rel <= 0.10,
                  "within_2sigma": abs(v - t) <= 2 * u + 1e-9}
    return out


def score(results: list[dict]) -> dict:
    lib = list(fx.LIBRARY)
    singles = [r for r in results if r["truth"]["kind"] == "single"]
    curve = {}
    for r in singles:
        name = r["truth"]["effect_list"][0]["name"]
        curve.setdefault(name, []).append({"spec": r["truth"]["effects"], "strength": r["truth"]["strength"],
                                           "detected": r["verdict"] != "none", "top1": top1(r) == name})
    thresholds = {}
    for name, rows in curve.items():
        rows.sort(key=lambda x: x["strength"])
        thr = None
        for k in range(len(rows)):
            if all(x["detected"] and x["top1"] for x in rows[k:]):
                thr = {"weakest_detected": rows[k]["spec"], "strength": rows[k]["strength"],
                       "strongest_missed": rows[k - 1]["spec"] if k > 0 else None}
                break
        thresholds[name] = thr
    above = [r for r in singles if thresholds.get(r["truth"]["effect_list"][0]["name"]) is not None
             and r["truth"]["strength"] >= thresholds[r["truth"]["effect_list"][0]["name"]]["strength"]]
    cols = lib + ["none", "unexplained"]
    conf = {n: {c: 0 for c in cols} for n in lib}
    mags = []
    for r in singles:
        name = r["truth"]["effect_list"][0]["name"]
        guess = top1(r)
        conf[name]["unexplained" if guess.startswith("unexplained") else guess] += 1
        if guess == name:
            f = next(e for e in r["effects"] if e["name"] == name)
            t = dict(r["truth"]["effect_list"][0])
            mags.append({"effect": name, **{k: v for k, v in magnitude_ok(f, t).items()}})
    correct_above = [r for r in above if top1(r) == r["truth"]["effect_list"][0]["name"]]
    pairs = [r for r in results if r["truth"]["kind"] == "pair"]
    pair_ok = [r for r in pairs if {e["name"] for e in r["truth"]["effect_list"]} <= {e["name"] for e in r["effects"]}]
    nulls = [r for r in results if r["truth"]["kind"] == "null"]
    outs = [r for r in results if r["truth"]["kind"] == "outside"]
    mag_checks = [c for m in mags for k, c in m.items() if k != "effect"]
    closure_beh = {}
    for key in ("survival_gap_s", "fitness_gap", "path_distance_m", "sonar_mean_abs_m", "motion_rms_heading_rad",
                "motion_rms_along_m"):
        before = [r["closure"][key]["before"] for r in correct_above if key in r["closure"]]
        after = [r["closure"][key]["after"] for r in correct_above if key in r["closure"]]
        b, a = float(np.sum(before)) if before else 0.0, float(np.sum(after)) if after else 0.0
        closure_beh[key] = {"before_sum": b, "after_sum": a, "reduction": None if b <= 1e-12 else 1 - a / b}
    return {
        "n_cases": len(results),
        "detectability_threshold": thresholds,
        "detection_curve": curve,
        "top1_accuracy_above_threshold": len(correct_above) / len(above) if above else None,
        "n_above_threshold": len(above),
        "top1_accuracy_all_singles": sum(top1(r) == r["truth"]["effect_list"][0]["name"] for r in singles) / max(len(singles), 1),
        "confusion": conf,
        "pairs_both_named": len(pair_ok) / len(pairs) if pairs else None,
        "null_false_alarms": sum(not null_clean(r) for r in nulls) / len(nulls) if nulls else None,
        "null_verdicts": [r["verdict"] + (":" + "+".join(e["name"] for e in r["effects"]) if r["effects"] else "")
                          for r in nulls],
        "outside_called_unexplained": sum(r["verdict"] == "unexplained" for r in outs) / len(outs) if outs else None,
        "magnitudes": mags,
        "magnitude_within_10pct_or_2sigma": (sum(bool(c["within_10pct"]) or c["within_2sigma"] for c in mag_checks)
                                             / len(mag_checks)) if mag_checks else None,
        "magnitude_within_10pct": (sum(bool(c["within_10pct"]) for c in mag_checks if c["within_10pct"] is not None)
                                   / max(1, sum(c["within_10pct"] is not None for c in mag_checks))),
        "magnitude_within_2sigma": sum(c["within_2sigma"] for c in mag_checks) / len(mag_checks) if mag_checks else None,
        "closure_heldout_correct_cases": closure_beh,
        "mean_diagnosis_s": float(np.mean([r["elapsed_s"] for r in results])),
    }


def figures(results: list[dict], sc: dict, out: Path, suffix: str = "") -> None:
    from gprobot import plot
    plt = plot.plt
    lib = list(fx.LIBRARY)
    cols = lib + ["none", "unexplained"]
    m = np.array([[sc["confusion"][r][c] for c in cols] for r in lib])
    fig, ax = plt.subplots(figsize=(8, 5.5))
    ax.imshow(m, cmap="Blues")
    ax.set_xticks(range(len(cols)), cols, rotation=45, ha="right")
    ax.set_yticks(range(len(lib)), lib)
    for i in range(len(lib)):
        for j in range(len(cols)):
            if m[i, j]:
                ax.text(j, i, int(m[i, j]), ha="center", va="center")
    ax.set_xlabel("diagnosed (top-1)")
    ax.set_ylabel("hidden effect")
    ax.set_title("Blind validation: confusion of single library effects (all magnitudes)")
    fig.tight_layout()
    plot.save(fig, out / f"confusion{suffix}.png")
    mags = sc["magnitudes"]
    pts = [(f"{m['effect']}.{p}", c) for m in mags for p, c in m.items()
           if p != "effect" and c["true"] not in (0, 0.0)]
    if pts:
        fig, ax = plt.subplots(figsize=(8, 3.6))
        labels = sorted({k for k, _ in pts})
        for k, c in pts:
            x = labels.index(k)
            t = abs(c["true"])
            ax.errorbar(x, 100 * (c["fitted"] - c["true"]) / t, yerr=200 * c["sigma"] / t, fmt="o", ms=3,
                        color="tab:blue", capsize=2)
        ax.axhspan(-10, 10, color="0.9", zorder=0)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xticks(range(len(labels)), labels, rotation=45, ha="right", fontsize=7)
        ax.set_ylabel("fitted - true (% of true)")
        ax.set_ylim(-60, 60)
        ax.set_title("Magnitude error of correctly identified single effects (bars: 2 sigma; grey: 10 %)", fontsize=9)
        fig.tight_layout()
        plot.save(fig, out / f"magnitudes{suffix}.png")
    cl = sc["closure_heldout_correct_cases"]
    keys = [k for k, v in cl.items() if v["reduction"] is not None]
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.bar(keys, [100 * cl[k]["reduction"] for k in keys])
    ax.axhline(80, color="r", ls="--", lw=0.8, label="target 80 %")
    ax.set_ylabel("held-out gap reduction (%)")
    ax.tick_params(axis="x", labelrotation=30)
    ax.legend(fontsize=7)
    ax.set_title("How far: gap closed on held-out runs (correctly identified cases)", fontsize=9)
    fig.tight_layout()
    plot.save(fig, out / f"closure{suffix}.png")


def transfer_cases(results: list[dict], seeds, quick: bool, T: float) -> list:
    """Evolve in nominal vs corrected (the diagnosis' effects), test in the pseudo-reality."""
    from gprobot.sim.world import load_world
    world = load_world("corridor")
    picks = [r for r in results if r["truth"]["kind"] == "single" and r["verdict"] == "identified"
             and r["truth"]["effect_list"][0]["name"] in ("latency", "specular", "blind")]
    picks = sorted([r for r in picks if r["truth"].get("level") is not None],
                   key=lambda r: -r["truth"]["level"])[: (1 if quick else 3)]
    out = []
    for r in picks:
        reality = fx.parse_spec(r["truth"]["effects"])
        corrected = fx.parse_spec(r["spec"])
        res = closure.transfer(world, reality, corrected, seeds, population=20 if quick else 30,
                               generations=3 if quick else 6, cases=3, test_runs=10, time_limit_s=T)
        out.append({"reality": r["truth"]["effects"], "corrected": r["spec"], **res})
    return out


def _suffix(generator: str, quick: bool) -> str:
    return ("" if generator == "gprobot" else f"_{generator}") + ("_quick" if quick else "")


def validate(generator: str, a, out: Path) -> dict:
    """Record, diagnose and score one generator's pseudo-realities; write its results and figures."""
    T = 40.0 if a.quick else (60.0 if generator == "bridge" else 120.0)
    runs = 2
    suffix = _suffix(generator, a.quick)
    t0 = time.perf_counter()
    if a.from_results:
        prev = json.loads(Path(a.from_results).read_text())
        results = [r for r in prev["cases"] if a.cases is None or r["case"] in a.cases]
        t0 -= prev["score"].get("cases_elapsed_s", 0.0)
    else:
        from gprobot import runner
        cache = Path(a.cache) if a.cache else ROOT / "runs" / "gap_blind_validation_cache"
        scheduler = a.scheduler or (runner.INLINE if a.workers == 1 else None)
        tasks = case_tasks(generator, a.quick, a.seed, a.small, runs, T)
        if a.cases is not None:
            tasks = [tasks[i] for i in a.cases]
        results = runner.run_tasks(case_task, tasks, cache=cache,
                                   desc=f"{generator} pseudo-realities", unit="case", scheduler=scheduler,
                                   workers=a.workers, threads=1)
    if a.cases is not None:
        return cases_table(results, out / f"results{suffix}_cases.json")
    sc = score(results)
    sc["cases_elapsed_s"] = time.perf_counter() - t0
    sc["settings"] = {"generator": generator, "quick": a.quick, "small": a.small, "seed": a.seed,
                      "runs_per_controller": runs, "time_limit_s": T,
                      "controllers": PROGS[:2] if generator == "bridge" else PROGS, "levels": LEVELS}
    (out / f"results{suffix}.json").write_text(json.dumps({"score": sc, "cases": results}, indent=1, default=float)
                                               + "\n")
    if not a.no_transfer and generator == "gprobot":
        sc["transfer"] = transfer_cases(results, [a.seed + 1] if a.quick else [a.seed + 1, a.seed + 2],
                                        a.quick, 60.0 if a.quick else 120.0)
    sc["elapsed_s"] = time.perf_counter() - t0
    (out / f"results{suffix}.json").write_text(json.dumps({"score": sc, "cases": results}, indent=1, default=float)
                                               + "\n")
    figures(results, sc, out, suffix)
    print(f"--- {generator}")
    keys = ("n_cases", "top1_accuracy_above_threshold", "n_above_threshold", "top1_accuracy_all_singles",
            "pairs_both_named", "null_false_alarms", "null_verdicts", "outside_called_unexplained",
            "magnitude_within_10pct_or_2sigma", "magnitude_within_10pct", "magnitude_within_2sigma",
            "mean_diagnosis_s", "elapsed_s")
    for k in keys:
        print(f"{k}: {sc.get(k)}")
    print("detectability:", json.dumps({k: v and (v["weakest_detected"], v["strongest_missed"])
                                        for k, v in sc["detectability_threshold"].items()}))
    print("closure:", json.dumps({k: v["reduction"] for k, v in sc["closure_heldout_correct_cases"].items()}))
    for t in sc.get("transfer", []):
        print("transfer:", t["reality"], "nominal", t["nominal"]["mean_survived"], "corrected",
              t["corrected"]["mean_survived"], "of", t["test_runs"])
    return sc


#: the closure levels :func:`cases_table` prints per case
CASE_LEVELS = ("sonar_mean_abs_m", "survival_gap_s", "fitness_gap", "path_distance_m")


def cases_table(results: list[dict], path: Path) -> dict:
    """Some cases of a plan (``--cases``): each case's spec and held-out closure (before ->
    after, reduction), written to ``path`` and printed; no score (a subset is no sample)."""
    rows = [{"case": r["case"], "truth": r["truth"].get("effect_list"), "verdict": r["verdict"], "spec": r["spec"],
             "closure": {k: r["closure"][k] for k in CASE_LEVELS if k in r["closure"]}} for r in results]
    path.write_text(json.dumps({"cases": rows, "results": results}, indent=1, default=float) + "\n")
    for row in rows:
        print(f"case {row['case']}: {row['verdict']}; truth {row['truth']}; spec {row['spec']}")
        for k, v in row["closure"].items():
            red = "-" if v["reduction"] is None else f"{100 * v['reduction']:.0f} %"
            print(f"    {k:18s} {v['before']:.4g} -> {v['after']:.4g} ({red})")
    return {"cases": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="CI smoke: a handful of cases, short runs (*_quick files)")
    ap.add_argument("--small", action="store_true",
                    help="a smaller honest sample: gprobot 20 cases, foreign 28 (instead of 70 and 64)")
    ap.add_argument("--generator", choices=("gprobot", "foreign", "bridge", "both"), default="gprobot",
                    help="which pseudo-realities: gprobot's simulator, the foreign generator, the bridge + "
                         "emulator end to end, or gprobot and foreign (default gprobot)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "docs" / "gap"))
    ap.add_argument("--no-transfer", action="store_true", help="skip the evolve-and-transfer test")
    ap.add_argument("--workers", type=int, default=None,
                    help="worker processes of the local Dask cluster (default: one per core; 1: inline)")
    ap.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="run the cases on an existing Dask cluster (tcp://HOST:PORT; default $GPROBOT_SCHEDULER, "
                         "else a local cluster; 'inline': in this process, no Dask); docs/cluster.md")
    ap.add_argument("--cache", default=None, metavar="DIR",
                    help="one file per finished case, so a stopped validation resumes "
                         "(default runs/gap_blind_validation_cache)")
    ap.add_argument("--from-results", default=None, metavar="FILE",
                    help="re-score the cases of an earlier results file (no new diagnoses) and redo the figures")
    ap.add_argument("--cases", default=None, metavar="I,J,...",
                    help="only these cases of the plan (0-based): their specs and closure in "
                         "OUT/results[_GEN]_cases.json, no score, no figures")
    a = ap.parse_args(argv)
    if a.cases is not None:
        try:
            a.cases = [int(c) for c in a.cases.split(",") if c.strip()]
        except ValueError:
            ap.error(f"--cases takes case numbers separated by commas, got {a.cases!r}")
        n = len(PLANS["foreign" if a.generator == "both" else a.generator](a.quick, a.seed, a.small))
        if not a.cases or any(not 0 <= c < n for c in a.cases):
            ap.error(f"--cases: the plan has cases 0..{n - 1}, got {a.cases}")
        if a.generator == "both":
            ap.error("--cases takes one generator: give --generator gprobot, foreign or bridge")
    if a.workers is not None and a.workers < 1:
        ap.error(f"--workers must be at least 1, got {a.workers}")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    gens = ("gprobot", "foreign") if a.generator == "both" else (a.generator,)
    if a.from_results and len(gens) > 1:
        ap.error("--from-results re-scores one generator's file: give --generator too")
    for g in gens:
        validate(g, a, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
