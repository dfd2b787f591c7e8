"""``gprobot sweep``: GP runs over a grid of seeds x settings, one Dask task per point.

Every point is a ``gprobot evolve`` run with those settings (the same ``evolve.run`` and
``Simulator``, so the same result as ``gprobot evolve --seed S ...``); its run directory
(``stats.jsonl``, ``best.sexpr``, ``checkpoint.npz``, with the settings ``gprobot evolve``
stores) is written under ``--out`` by this process, so the workers need no shared disk.  A
point's ``result.json`` is written last: a rerun skips the points that have one.  The table
of all points is ``OUT/results.csv`` (and ``OUT/results.jsonl``, with the best programs).
"""
from __future__ import annotations

import argparse
import sys

from . import common

#: the grid options, in the order the points are enumerated (the seed varies fastest)
GRID = ("env", "fitness_cases", "fitness", "effects", "population", "generations", "seeds")

COLUMNS = ("point", "env", "fitness_cases", "fitness", "effects", "population", "generations", "seed",
           "best_raw", "best_adjusted", "best_generation", "best_size", "success", "success_strict",
           "mean_survival_s", "min_survival_s", "survival_s", "rs", "wall_s", "cpu_s", "run_dir")


def register(p: argparse.ArgumentParser) -> None:
    p.description = ("GP runs over a grid: every combination of the listed settings and seeds is one "
                     "'gprobot evolve' run, run as an independent task on Dask (a local cluster by "
                     "default). Grid options take comma-separated lists (integers also ranges a-b); "
                     "--effects takes specs separated by '|'.")
    p.add_argument("--seeds", default="1", metavar="LIST", help="seeds, e.g. 1,2,3 or 1-20 (default: 1)")
    p.add_argument("--env", default="corridor", metavar="LIST",
                   help="environment ids or files, e.g. corridor,large (default: corridor)")
    p.add_argument("--fitness-cases", default="3", metavar="LIST", help="numbers of fitness cases (default: 3)")
    p.add_argument("--fitness", default="sqrt", metavar="LIST", help="raw fitness functions: sqrt,cubed (default: sqrt)")
    p.add_argument("--effects", default="none", metavar="SPECS",
                   help="effect specs separated by '|', e.g. 'none|latency:latency_s=0.3' (default: none)")
    p.add_argument("--population", default="75", metavar="LIST", help="population sizes (default: 75)")
    p.add_argument("--generations", default="50", metavar="LIST", help="numbers of generations (default: 50)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder of the run directories and the results table")
    p.add_argument("--workers", type=common.positive_int, default=None, metavar="N",
                   help="worker processes of the local Dask cluster (default: one per core)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing Dask cluster (tcp://HOST:PORT; default $GPROBOT_SCHEDULER, else a local "
                        "cluster; 'inline': in this process, no Dask); see docs/cluster.md")
    p.add_argument("--threads", type=common.positive_int, default=None, metavar="N",
                   help="simulator threads per run (default: 1 per worker; never changes results)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


# --------------------------------------------------------------------------- the grid
def int_list(text: str, option: str, least: int) -> list[int]:
    """``1,2,5-7`` -> [1, 2, 5, 6, 7] (duplicates dropped, order kept); a bad item is a UsageError."""
    from ..errors import UsageError
    out: list[int] = []
    for item in text.split(","):
        item = item.strip()
        lo, sep, hi = item.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            a, b = least - 1, least - 1
        if a < least or b < a:
            raise UsageError(f"{option}: {item!r} is not an integer >= {least} or a range a-b (in {text!r})")
        out.extend(v for v in range(a, b + 1) if v not in out)
    return out


def str_list(text: str, sep: str = ",") -> list[str]:
    out: list[str] = []
    for item in (s.strip() for s in text.split(sep)):
        if item and item not in out:
            out.append(item)
    return out


def grid(args: argparse.Namespace) -> list[dict]:
    """The points of the grid (JSON-able task dicts), checked before anything runs."""
    import itertools
    from ..config import FITNESS_FUNCTIONS
    from ..errors import UsageError
    from ..sim.effects import format_spec, parse_spec
    from ..sim.simulator import Simulator
    envs = str_list(args.env)
    fitnesses = str_list(args.fitness)
    for f in fitnesses:
        if f not in FITNESS_FUNCTIONS:
            raise UsageError(f"--fitness: unknown fitness function {f!r} (choose from {', '.join(FITNESS_FUNCTIONS)})")
    effects = []
    for spec in str_list(args.effects, "|"):
        try:
            effects.append(format_spec(parse_spec(spec)))
        except ValueError as exc:
            raise UsageError(f"--effects {spec!r}: {exc}") from None
    lists = {"env": envs, "fitness_cases": int_list(args.fitness_cases, "--fitness-cases", 1),
             "fitness": fitnesses, "effects": list(dict.fromkeys(effects)),
             "population": int_list(args.population, "--population", 2),
             "generations": int_list(args.generations, "--generations", 1),
             "seeds": int_list(args.seeds, "--seeds", 0)}
    for name, values in lists.items():
        if not values:
            raise UsageError(f"--{name.replace('_', '-')}: empty list")
    import dataclasses
    from ..config import GPConfig
    for k, f, pop, gens in itertools.product(lists["fitness_cases"], fitnesses, lists["population"],
                                             lists["generations"]):
        try:
            dataclasses.replace(GPConfig(), population=pop, generations=gens, fitness=f, fitness_cases=k)
        except ValueError as exc:
            raise UsageError(f"--population {pop} --generations {gens}: {exc}") from None
    worlds = {e: common.load_world_or_fail(e) for e in envs}
    for e, k, f, fx in itertools.product(envs, lists["fitness_cases"], fitnesses, lists["effects"]):
        try:
            Simulator(worlds[e], cases=k, fitness=f, effects=fx)
        except ValueError as exc:
            raise UsageError(f"--fitness-cases {k} with --env {e}: {exc}") from None
    points = []
    for e, k, f, fx, pop, gens, seed in itertools.product(*(lists[n] for n in GRID)):
        points.append({"env": e, "env_name": worlds[e].name, "fitness_cases": k, "fitness": f, "effects": fx,
                       "population": pop, "generations": gens, "seed": seed})
    return points


def point_name(p: dict) -> str:
    """The run directory of a point, made of its settings (effects by a short hash)."""
    import hashlib
    name = f"{p['env_name']}_c{p['fitness_cases']}_{p['fitness']}_p{p['population']}_g{p['generations']}_s{p['seed']}"
    if p["effects"] != "none":
        name += "_fx" + hashlib.sha256(p["effects"].encode()).hexdigest()[:8]
    return name


# --------------------------------------------------------------------------- one point
def run_point(p: dict) -> dict:
    """One GP run as a runner task: the point's settings -> its row and its run directory's files."""
    import base64
    import dataclasses
    import tempfile
    import time
    from pathlib import Path
    from .. import evolve, tree
    from ..config import GPConfig
    from ..fitness import strict_success
    from ..sim.simulator import Simulator
    cfg = dataclasses.replace(GPConfig(), population=p["population"], generations=p["generations"],
                              fitness=p["fitness"], fitness_cases=p["fitness_cases"])
    # the settings 'gprobot evolve' stores, so the run directory is one of its own
    settings = {"env": p["env"], "effects": p["effects"], "robot": None, "robot_time_limit_s": None,
                "robot_time_scale": None}
    sim = Simulator(p["env"], cases=p["fitness_cases"], effects=p["effects"], fitness=p["fitness"], seed=p["seed"])
    t0, c0 = time.perf_counter(), time.process_time()
    with tempfile.TemporaryDirectory(prefix="gprobot-sweep-") as tmp:
        res = evolve.run(cfg, sim, p["seed"], out_dir=tmp, settings=settings)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        # every file evolve.run wrote: stats.jsonl, best.sexpr, checkpoint.npz
        files = {f.name: base64.b64encode(f.read_bytes()).decode() for f in sorted(Path(tmp).iterdir())
                 if f.is_file()}
    best = sim.evaluate_cases(tree.Population.from_sexprs([res.best_program]))
    success = bool(best.success[0])
    rs = best.unbalanced_turning[0]
    row = {"point": point_name(p), **{k: p[k] for k in ("env", "fitness_cases", "fitness", "effects",
                                                         "population", "generations", "seed")},
           "best_raw": res.best_raw, "best_adjusted": res.best_adjusted, "best_generation": res.best_generation,
           "best_size": int(tree.size(res.best_codes)), "success": success,
           "success_strict": bool(strict_success(success, rs)),
           "mean_survival_s": float(best.survival_s[0].mean()), "min_survival_s": float(best.survival_s[0].min()),
           "survival_s": [float(x) for x in best.survival_s[0]], "rs": [float(x) for x in rs],
           "wall_s": wall, "cpu_s": cpu, "best_program": res.best_program}
    return {**row, "files": files}


class PointStore:
    """A point's cache: its run directory's files, then ``result.json`` (the row) last."""

    suffix = ".json"

    def save(self, path, result: dict) -> None:
        import base64
        from .. import runner
        row = {k: v for k, v in result.items() if k != "files"}
        row["run_dir"] = str(path.parent)
        for name, data in result.get("files", {}).items():
            runner._atomic_write(path.parent / name, base64.b64decode(data))
        runner.JSON.save(path, row)

    def load(self, path) -> dict:
        from .. import runner
        return runner.JSON.load(path)


# --------------------------------------------------------------------------- the command
def run(args: argparse.Namespace) -> int:
    import csv
    import io
    import json
    from pathlib import Path
    from .. import runner
    from ..errors import UsageError
    points = grid(args)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create {out}: {exc.strerror or exc}") from None
    n_cached = sum((out / point_name(p) / "result.json").exists() for p in points)
    print(f"sweep: {len(points)} point(s) ({n_cached} already done) -> {out}", file=sys.stderr)
    failed = None
    cache = (lambda p: out / point_name(p) / "result.json")
    try:
        runner.run_tasks(run_point, points, cache=cache, key=point_name, store=PointStore(),
                         desc="sweep GP runs", unit="run", scheduler=args.scheduler, workers=args.workers,
                         threads=args.threads, progress=not args.no_progress)
    except runner.TasksFailed as exc:
        failed = exc                   # the table still lists every point that finished
    # the rows as cached (result.json, with run_dir), whether run now or before
    done = [r for r in runner.load_cached(points, cache, key=point_name, store=PointStore()) if r is not None]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in done:
        w.writerow({**r, "survival_s": ";".join(f"{x:.6g}" for x in r["survival_s"]),
                    "rs": ";".join(f"{x:.6g}" for x in r["rs"])})
    runner._atomic_write(out / "results.csv", buf.getvalue().encode())
    runner._atomic_write(out / "results.jsonl",
                         "".join(json.dumps(r, sort_keys=False) + "\n" for r in done).encode())
    for r in done:
        print(f"{r['point']:40s} best raw {r['best_raw']:.4f}  size {r['best_size']:5d}  "
              f"successful {'yes' if r['success_strict'] else 'no '} (survived {'yes' if r['success'] else 'no'})  "
              f"mean survival {r['mean_survival_s']:.0f} s")
    print(f"results   {out / 'results.csv'}, {out / 'results.jsonl'} ({len(done)} of {len(points)} points)")
    if failed is not None:
        raise failed
    return 0
