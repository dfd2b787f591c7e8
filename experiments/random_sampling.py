"""Paper 4.4, Fig. 10: random sampling of ramped half-and-half individuals (no evolution).

Setting: as a GP run of paper 4.2 (small corridor, 3 fitness cases, fitness
1 - D(1 - sqrt(R_s))), initial depths 2..6.  Seed ``--seed + s`` (s = 0 .. K-1) gives 3,750
individuals, as many as one GP run of 75 x 50 evaluates.  The paper found no successful
individual in the first 3,750 and one in 75,000 (K = 20, "continuing the search with different
random seeds yielding a total of 75000"; the first 3,750 are part of the 75,000 here too).
The scatter plot shows all of them (raw fitness against size; survival against R_s) beside
the best individuals of the evolved 3-case runs of ``fig7_fitness_cases.py``, when its JSON
is present.  The same sampling is ``gprobot sample -n 3750 --seeds 20``.

Each seed's outcome is cached under ``--cache`` (npz); a stopped full run resumes, and
``--no-run`` aggregates the seeds already cached.  The seeds are independent tasks on Dask
(``gprobot.runner``): a local cluster by default, ``--scheduler`` for an existing one.

    python experiments/random_sampling.py [--quick] [--seeds 20] [--workers 2]
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

PAPER = {"first": (0, 3750), "all": (1, 75000)}
THRESHOLDS = (0.1, 0.25, 0.5, 0.75, 0.9)


def sample_job(job: dict) -> dict:
    """One seed: sample and return compact arrays (runs in a worker process)."""
    from gprobot.config import RobotConfig
    from gprobot.sampling import sample
    robot = RobotConfig() if job["time_limit_s"] is None else RobotConfig(time_limit_s=job["time_limit_s"])
    t0 = time.perf_counter()
    res = sample(job["n"], job["seed"], "corridor", 3, "sqrt", robot=robot, threads=1)
    wall = time.perf_counter() - t0
    b = res.best()
    strict = np.flatnonzero(res.success_strict)
    return {"seed": job["seed"], "n": res.n, "wall_s": wall, "code_fingerprint": C.code_fingerprint(),
            "sizes": res.sizes.astype(np.int32), "depths": res.population.depths(),
            "raw": res.raw, "survival_s": res.survival_s.astype(np.float32), "reason": res.reason,
            "rs": res.rs.astype(np.float32),
            "best_program": res.population.sexpr(b),
            "strict_index": strict.astype(np.int64),
            "strict_programs": np.array([res.population.sexpr(int(i)) for i in strict], dtype=str)}


def cache_key(job: dict) -> str:
    return f"seed{job['seed']}_n{job['n']}_t{job['time_limit_s'] or 300:g}"


def cache_path(cache: Path, job: dict) -> Path:
    return cache / f"{cache_key(job)}.npz"


def main(argv=None) -> int:
    p = C.parser(__doc__.splitlines()[0], cluster=True)
    p.add_argument("--seeds", type=int, default=20, help="number of seeds of 3750 (paper: 20 = 75000)")
    p.add_argument("--cache", type=Path, default=None, help="per-seed cache (default OUT/runs/random_sampling)")
    p.add_argument("--no-run", action="store_true", help="aggregate the cached seeds only")
    args = p.parse_args(argv)
    quick = args.quick
    n, tlim = (60, 20.0) if quick else (3750, None)
    k = 2 if quick and args.seeds == 20 else args.seeds
    tag = "fig10_random_sampling_quick" if quick else "fig10_random_sampling"
    cache = args.cache or (args.out / "runs" / ("random_sampling_quick" if quick else "random_sampling"))
    jobs = [{"seed": args.seed + s, "n": n, "time_limit_s": tlim} for s in range(k)]
    t0 = time.perf_counter()
    if not args.no_run:
        run_seeds(jobs, cache, args.workers, args.scheduler)
    wall = time.perf_counter() - t0
    parts = [dict(np.load(cache_path(cache, j), allow_pickle=False)) for j in jobs if cache_path(cache, j).exists()]
    if not parts:
        print("no cached seeds to aggregate", file=sys.stderr)
        return 1
    doc, data = aggregate(parts, tlim)
    doc.update(command=C.command_line(), base_seed=args.seed, seeds_asked=k, wall_s=wall, quick=quick,
               individuals_per_seed=n, time_limit_s=tlim or 300.0)
    evolved = load_evolved(args.out, quick)
    doc["evolved_contrast"] = evolved
    png = args.out / f"{tag}.png"
    plot(doc, data, evolved, png, tlim)
    doc["figure"] = png.name
    C.write_json(args.out / f"{tag}.json", doc)
    f, a = doc["first_seed"], doc["all_seeds"]
    print(f"first seed: {f['n']} individuals, {f['success']['k']} survived all cases, "
          f"{f['success_strict']['k']} not circling (paper 0 of 3750)")
    print(f"all seeds : {a['n']} individuals, {a['success']['k']} survived all cases, "
          f"{a['success_strict']['k']} not circling (paper 1 of 75000)")
    print(f"best      : raw {doc['best']['raw']:.4f}, size {doc['best']['size']}: {doc['best']['program'][:120]}")
    print(f"wrote {png} and {png.with_suffix('.json')}")
    return 0


def run_seeds(jobs, cache: Path, workers: int | None, scheduler: str | None = None) -> None:
    """Sample the seeds not cached yet, one Dask task per seed (``gprobot.runner``)."""
    from gprobot import runner
    C.run_jobs(jobs, workers, cache, desc="random individuals", fn=sample_job, key=cache_key,
               scheduler=scheduler, store=runner.NPZ, unit="ind", weight=lambda j: j["n"])


def _counts(parts) -> dict:
    reason = np.concatenate([p["reason"] for p in parts])
    rs = np.concatenate([p["rs"] for p in parts])
    success = np.all(reason == 0, axis=1)
    strict = C.strict_success(success, rs)
    n = len(success)
    return {"n": n, "success": int(success.sum()), "strict": int(strict.sum()),
            "strict_at": {str(t): int((success & np.all(rs <= t, axis=1)).sum()) for t in THRESHOLDS}}


def aggregate(parts, tlim):
    from gprobot.config import RobotConfig
    from gprobot.sim.simulator import Simulator
    first, allc = _counts(parts[:1]), _counts(parts)
    pf, pa = PAPER["first"], PAPER["all"]
    data = {key: np.concatenate([p[key] for p in parts]) for key in ("sizes", "raw", "survival_s", "rs", "reason")}
    data["success"] = np.all(data["reason"] == 0, axis=1)
    data["strict"] = C.strict_success(data["success"], data["rs"])
    best_i = int(np.argmin(data["raw"]))
    seed_of = np.concatenate([np.full(len(p["raw"]), int(p["seed"])) for p in parts])
    best_seed = int(seed_of[best_i])
    best_prog = str(next(p["best_program"] for p in parts if int(p["seed"]) == best_seed))
    robot = RobotConfig() if tlim is None else RobotConfig(time_limit_s=tlim)
    sim = Simulator("corridor", cases=3, robot=robot, threads=1)
    best = C.describe_program(sim, best_prog)
    best["seed"] = best_seed
    best["turning"] = [C.turning_behaviour(t) for t in sim.trajectories(best_prog)]
    strict_programs = [str(s) for p in parts for s in p["strict_programs"]]
    walls = [float(p["wall_s"]) for p in parts]
    doc = {
        "experiment": "paper 4.4 / Fig. 10: random ramped half-and-half individuals, corridor, 3 cases, sqrt",
        "success_definitions": {
            "success": "survived the full time limit in every fitness case (spec b21.md)",
            "success_strict": f"success and R_s <= {C.CIRCLING_RS} in every case (not a circler)"},
        "seeds": [int(p["seed"]) for p in parts],
        "first_seed": {"n": first["n"], "seed": int(parts[0]["seed"]),
                       "success": C.count_summary(first["success"], first["n"], pf[0], pf[1]),
                       "success_strict": C.count_summary(first["strict"], first["n"], pf[0], pf[1]),
                       "strict_at_threshold": first["strict_at"]},
        "all_seeds": {"n": allc["n"],
                      "success": C.count_summary(allc["success"], allc["n"], pa[0], pa[1]),
                      "success_strict": C.count_summary(allc["strict"], allc["n"], pa[0], pa[1]),
                      "strict_at_threshold": allc["strict_at"]},
        "best": best,
        "strict_programs": strict_programs[:200],
        "strict_programs_total": len(strict_programs),
        "size_stats": {"mean": float(data["sizes"].mean()), "median": float(np.median(data["sizes"])),
                       "max": int(data["sizes"].max())},
        "seconds_per_seed": walls,
        "individuals_per_second": float(sum(len(p["raw"]) for p in parts) / max(sum(walls), 1e-9)),
    }
    return doc, data


def load_evolved(out: Path, quick: bool) -> dict | None:
    path = out / ("fig7_quick.json" if quick else "fig7.json")
    if not path.exists():
        return None
    d = json.loads(path.read_text())
    t = d["table"]["3"]
    return {"source": path.name, "runs": t["runs"], "best_raw": t["best_raw"], "best_size": t["best_size"]}


def plot(doc, data, evolved, png, tlim):
    import matplotlib.pyplot as plt
    from gprobot import plot as gplot
    from gprobot.config import RobotConfig
    from gprobot.sim.simulator import Simulator
    robot = RobotConfig() if tlim is None else RobotConfig(time_limit_s=tlim)
    sim = Simulator("corridor", cases=3, robot=robot, threads=1)
    fig = plt.figure(figsize=(15, 5.2))
    gs = fig.add_gridspec(1, 3, width_ratios=[1.5, 1, 1])
    ax = fig.add_subplot(gs[0])
    trs = sim.trajectories(doc["best"]["program"])
    gplot.paths_figure(sim.world, trs, ax=ax,
                       labels=[f"case {k + 1}: {t.survival_s:.0f} s {t.reason}" for k, t in enumerate(trs)])
    ax.legend(fontsize=6, loc="lower right")
    b = doc["best"]
    ax.set_title(f"best random individual (seed {b['seed']}): size {b['size']}, raw {b['raw']:.3f}", fontsize=9)
    dead = ~data["success"]
    circ = data["success"] & ~data["strict"]
    strict = data["strict"]
    jitter = np.random.default_rng(0).uniform(-0.3, 0.3, len(data["sizes"]))
    ax = fig.add_subplot(gs[1])
    ax.scatter(data["sizes"][dead] + jitter[dead], data["raw"][dead], s=2, c="0.6", alpha=0.3,
               label=f"did not survive ({dead.sum()})", rasterized=True)
    ax.scatter(data["sizes"][circ] + jitter[circ], data["raw"][circ], s=2, c="tab:blue", alpha=0.4,
               label=f"survived, circling ({circ.sum()})", rasterized=True)
    ax.scatter(data["sizes"][strict], data["raw"][strict], s=14, c="tab:red",
               label=f"survived, not circling ({strict.sum()})")
    if evolved:
        ax.scatter(evolved["best_size"], evolved["best_raw"], s=70, marker="*", c="black",
                   label=f"evolved best, 3-case runs ({evolved['runs']})")
    ax.set_xscale("log")
    ax.set_xlabel("size (nodes)")
    ax.set_ylabel("raw fitness (mean of 3 cases; minimised)")
    ax.set_title(f"{len(data['raw'])} random individuals", fontsize=9)
    ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2)
    ax = fig.add_subplot(gs[2])
    ms = data["survival_s"].mean(axis=1)
    mr = data["rs"].mean(axis=1)
    ax.scatter(mr[dead], ms[dead], s=2, c="0.6", alpha=0.3, rasterized=True)
    ax.scatter(mr[circ], ms[circ], s=2, c="tab:blue", alpha=0.4, rasterized=True)
    ax.scatter(mr[strict], ms[strict], s=14, c="tab:red")
    ax.set_xlabel("R_s (mean of 3 cases)")
    ax.set_ylabel("survival time (s, mean of 3 cases)")
    ax.set_title("survival against unbalanced turning", fontsize=9)
    gplot.save(fig, png)


if __name__ == "__main__":
    sys.exit(main())
