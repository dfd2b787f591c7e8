"""Shared pieces of the paper-reproduction scripts (paper 4; ``docs/results.md``).

* :class:`CaseFitness`: the simulator as the GP engine's fitness seam, with a cache of
  programs already evaluated (the nominal simulator is deterministic and ignores the
  generation, so an identical program always gets identical results: copies made by
  reproduction, or crossovers that swap identical subtrees, are not simulated twice) and
  the per-individual extras the scripts need (survival, R_s, both success criteria).
* :func:`run_gp_job`: one GP run as a picklable job for a process pool, returning a
  JSON-able summary.
* small exact statistics (Wilson and Clopper-Pearson intervals, Fisher's exact test)
  written with :func:`math.comb`, because scipy is not installed.
* argument parsing and JSON output shared by every script.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:          # run as `python experiments/x.py` from anywhere
    sys.path.insert(0, str(ROOT))

FIGURES = ROOT / "figures"
INDIVIDUALS = Path(__file__).resolve().parent / "individuals"

from gprobot.sampling import CIRCLING_RS  # noqa: E402  (one definition: R_s above it = circler)


# --------------------------------------------------------------------------- fitness seam
class CaseFitness:
    """Simulator fitness with a program cache and the extras the experiments report.

    Extras per individual: ``survival_s`` (mean over cases), ``min_survival_s``,
    ``rs`` (mean R_s), ``max_rs``, ``success`` (spec: survived T in every case) and
    ``success_strict`` (spec success and R_s <= :data:`CIRCLING_RS` in every case).
    """

    def __init__(self, world="corridor", cases=3, fitness="sqrt", robot=None, threads=1):
        from gprobot.config import RobotConfig
        from gprobot.sim.simulator import Simulator
        self.sim = Simulator(world, cases=cases, fitness=fitness,
                             robot=robot if robot is not None else RobotConfig(), threads=threads)
        self.cache: dict[bytes, tuple] = {}
        self.simulated = 0
        self.requested = 0

    def evaluate(self, population):
        """Per-case arrays (survival, rotation, reason, raw, R_s) for a population, cached."""
        from gprobot import tree
        n = len(population)
        keys = [population.program(i).tobytes() for i in range(n)]
        todo, seen = [], set()
        for i, k in enumerate(keys):
            if k not in self.cache and k not in seen:
                todo.append(i)
                seen.add(k)
        if todo:
            res = self.sim.evaluate_cases(tree.Population.from_programs(population.program(i) for i in todo))
            rs = res.unbalanced_turning
            for j, i in enumerate(todo):
                self.cache[keys[i]] = (res.survival_s[j].copy(), res.reason[j].copy(),
                                       res.raw_case[j].copy(), rs[j].copy())
        self.simulated += len(todo)
        self.requested += n
        rows = [self.cache[k] for k in keys]
        return tuple(np.array([r[f] for r in rows]) for f in range(4))

    def __call__(self, population, generation=0):
        from gprobot.evolve import FitnessResult
        survival, reason, raw_case, rs = self.evaluate(population)
        success = np.all(reason == 0, axis=1)
        strict = success & np.all(rs <= CIRCLING_RS, axis=1)
        return FitnessResult(raw=raw_case.mean(axis=1), extras={
            "survival_s": survival.mean(axis=1), "min_survival_s": survival.min(axis=1),
            "rs": rs.mean(axis=1), "max_rs": rs.max(axis=1),
            "success": success, "success_strict": strict})


def describe_program(sim, program: str) -> dict:
    """Per-case outcome of one program (JSON-able)."""
    from gprobot import tree
    res = sim.evaluate_cases(tree.Population.from_sexprs([program]))
    from gprobot.sim.kernel import REASONS
    rs = res.unbalanced_turning[0]
    success = bool(res.success[0])
    return {
        "program": program,
        "size": int(tree.size(tree.parse(program))),
        "depth": int(tree.depth(tree.parse(program))),
        "raw": float(res.raw[0]), "adjusted": float(1.0 / (1.0 + res.raw[0])),
        "survival_s": [float(x) for x in res.survival_s[0]],
        "reason": [REASONS[int(r)] for r in res.reason[0]],
        "rs": [float(x) for x in rs],
        "raw_case": [float(x) for x in res.raw_case[0]],
        "success": success,
        "success_strict": bool(success and np.all(rs <= CIRCLING_RS)),
    }


def turning_behaviour(trajectory) -> dict:
    """How a path turns: fractions of time left / straight / right, direction switches per minute."""
    turn = np.sign(np.round(trajectory.cmd[:, 0], 9))
    if len(turn) == 0:
        return {"left": 0.0, "straight": 0.0, "right": 0.0, "switches_per_min": 0.0}
    nz = turn[turn != 0]
    switches = int(np.count_nonzero(np.diff(nz) != 0)) if len(nz) > 1 else 0
    minutes = max(trajectory.survival_s, 1e-9) / 60.0
    return {"left": float(np.mean(turn > 0)), "straight": float(np.mean(turn == 0)),
            "right": float(np.mean(turn < 0)), "switches_per_min": switches / minutes}


# --------------------------------------------------------------------------- one GP run
_CODE_FILES = ("gprobot/sim/*.py", "gprobot/interpreter.py", "gprobot/tree.py", "gprobot/evolve.py",
               "gprobot/config.py", "envs/*.json")
_FINGERPRINT: str | None = None


def code_fingerprint() -> str:
    """sha256 (first 16 hex) over the simulator, interpreter, GP engine and env files.

    Computed once per process, right after the simulator is imported, so it names the code
    a worker actually ran (the files may change while a long full run goes on).
    """
    global _FINGERPRINT
    if _FINGERPRINT is None:
        import hashlib
        import gprobot.sim.simulator  # noqa: F401  (import first, then hash what was imported)
        h = hashlib.sha256()
        for pattern in _CODE_FILES:
            for f in sorted(ROOT.glob(pattern)):
                h.update(f.relative_to(ROOT).as_posix().encode())
                h.update(f.read_bytes())
        _FINGERPRINT = h.hexdigest()[:16]
    return _FINGERPRINT


def run_gp_job(job: dict) -> dict:
    """One GP run (picklable job dict -> JSON-able summary); single-threaded simulator.

    job keys: seed, world, cases, fitness, population, generations, time_limit_s (None = 300).
    """
    from gprobot import evolve
    from gprobot.config import GPConfig, RobotConfig
    robot = RobotConfig() if job.get("time_limit_s") is None else RobotConfig(time_limit_s=job["time_limit_s"])
    fit = CaseFitness(job["world"], job["cases"], job["fitness"], robot=robot, threads=1)
    fingerprint = code_fingerprint()
    cfg = replace(GPConfig(), population=job["population"], generations=job["generations"],
                  fitness=job["fitness"], fitness_cases=job["cases"])
    t0, c0 = time.perf_counter(), time.process_time()
    res = evolve.run(cfg, fit, seed=job["seed"])
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    history = []
    for h in res.history:
        history.append({k: v for k, v in h.items() if k != "best_program"})
    best = describe_program(fit.sim, res.best_program)
    return {
        "job": job, "seed": job["seed"], "wall_s": wall, "cpu_s": cpu,
        "code_fingerprint": fingerprint,
        "simulated": fit.simulated, "requested": fit.requested,
        "best_program": res.best_program, "best_generation": res.best_generation,
        "best": best,
        "any_success": any(h["mean_success"] > 0 for h in res.history),
        "any_success_strict": any(h["mean_success_strict"] > 0 for h in res.history),
        "history": history,
    }


def run_jobs(jobs: Sequence[dict], workers: int, cache_dir: Path | None, desc: str,
             fn: Callable[[dict], dict] = run_gp_job, key: Callable[[dict], str] | None = None) -> list[dict]:
    """Run jobs in a process pool with a progress bar; finished jobs are cached as JSON.

    A job whose cache file exists is not run again (so a stopped full run resumes where it
    was); results come back in job order.
    """
    from tqdm import tqdm
    key = key or (lambda j: f"{j['world']}_{j['fitness']}_c{j['cases']}_p{j['population']}"
                            f"_g{j['generations']}_t{j.get('time_limit_s') or 300}_s{j['seed']}")
    results: dict[int, dict] = {}
    todo = []
    for i, j in enumerate(jobs):
        path = cache_dir / f"{key(j)}.json" if cache_dir is not None else None
        if path is not None and path.exists():
            results[i] = json.loads(path.read_text())
        else:
            todo.append((i, j, path))
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc=desc, unit="run", file=sys.stderr)

    def done(i, path, r):
        results[i] = r
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(r))
            os.replace(tmp, path)
        bar.update(1)

    if workers <= 1 or len(todo) <= 1:
        for i, j, path in todo:
            done(i, path, fn(j))
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futs = {pool.submit(fn, j): (i, path) for i, j, path in todo}
            for f in as_completed(futs):
                i, path = futs[f]
                done(i, path, f.result())
    bar.close()
    return [results[i] for i in range(len(jobs))]


# --------------------------------------------------------------------------- statistics
def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score 95 % interval for k successes in n trials."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, mid - half), min(1.0, mid + half))


def _log_comb(n: int, k: int) -> float:
    return math.lgamma(n + 1) - math.lgamma(k + 1) - math.lgamma(n - k + 1)


def _binom_cdf(k: int, n: int, p: float) -> float:
    """P(X <= k), X ~ Binomial(n, p), summed in log space (n may be 75,000)."""
    if p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 1.0 if k >= n else 0.0
    lp, lq = math.log(p), math.log1p(-p)
    return min(1.0, sum(math.exp(_log_comb(n, i) + i * lp + (n - i) * lq) for i in range(0, k + 1)))


def clopper_pearson(k: int, n: int, alpha: float = 0.05) -> tuple[float, float]:
    """Exact (Clopper-Pearson) interval, by bisection on the binomial tails."""
    if n == 0:
        return (0.0, 1.0)
    lower = 0.0 if k == 0 else _bisect_increasing(lambda p: 1 - _binom_cdf(k - 1, n, p), alpha / 2)
    upper = 1.0 if k == n else _bisect_decreasing(lambda p: _binom_cdf(k, n, p), alpha / 2)
    return (lower, upper)


def _bisect_increasing(f, target):
    """p with f(p) = target for f increasing in p on [0, 1]."""
    lo, hi = 0.0, 1.0
    for _ in range(100):
        mid = (lo + hi) / 2
        if f(mid) < target:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


def _bisect_decreasing(f, target):
    lo, hi = 0.0, 1.0
    for _ in range(100):
        mid = (lo + hi) / 2
        if f(mid) > target:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


def fisher_exact(a: int, b: int, c: int, d: int) -> float:
    """Two-sided Fisher exact p-value for the 2x2 table [[a, b], [c, d]].

    Sums the hypergeometric probabilities of all tables with the same margins that are
    no more likely than the observed one (the usual two-sided definition).
    """
    r1, c1, n = a + b, a + c, a + b + c + d
    def logp(x):
        return _log_comb(c1, x) + _log_comb(n - c1, r1 - x) - _log_comb(n, r1)
    lp_obs = logp(a)
    lo, hi = max(0, r1 - (n - c1)), min(r1, c1)
    return min(1.0, sum(math.exp(logp(x)) for x in range(lo, hi + 1) if logp(x) <= lp_obs + 1e-7))


def count_summary(k: int, n: int, paper_k: int | None = None, paper_n: int | None = None) -> dict:
    """A count with its intervals and, if given, the comparison with the paper's count."""
    out = {"k": int(k), "n": int(n), "wilson95": wilson(k, n), "clopper_pearson95": clopper_pearson(k, n)}
    if paper_k is not None and paper_n is not None:
        out["paper_k"], out["paper_n"] = int(paper_k), int(paper_n)
        out["paper_clopper_pearson95"] = clopper_pearson(paper_k, paper_n)
        out["fisher_p_vs_paper"] = fisher_exact(k, n - k, paper_k, paper_n - paper_k)
    return out


# --------------------------------------------------------------------------- CLI + output
def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--seed", type=int, default=1, help="base seed (run r uses seed + r); default 1")
    p.add_argument("--quick", action="store_true",
                   help="tiny smoke-test settings (CI); the numbers mean nothing")
    p.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    p.add_argument("--out", type=Path, default=FIGURES, help="output folder (default figures/)")
    return p


def environment_info() -> dict:
    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                                capture_output=True, text=True, timeout=5).stdout.strip()
    except Exception:  # noqa: BLE001 - provenance is best effort
        commit = ""
    return {"python": platform.python_version(), "machine": platform.machine(),
            "cpus": os.cpu_count(), "commit": commit}


def write_json(path: Path, doc: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"schema": 1, **doc, "environment": environment_info(), "code_fingerprint": code_fingerprint()}
    path.write_text(json.dumps(doc, indent=1, default=_json_default) + "\n")
    return path


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-able: {type(o).__name__}")


def command_line() -> str:
    """The command that produced an output, with the script path relative to the repository."""
    script = Path(sys.argv[0]).resolve()
    shown = script.relative_to(ROOT).as_posix() if script.is_relative_to(ROOT) else sys.argv[0]
    return " ".join(["python", shown] + sys.argv[1:])


def read_individual(name: str) -> str:
    """An s-expression file of experiments/individuals/ (comments start with ';')."""
    from gprobot import tree
    text = (INDIVIDUALS / f"{name}.sexpr").read_text()
    code = " ".join(line.split(";", 1)[0] for line in text.splitlines())
    return tree.to_sexpr(tree.parse(code))          # canonical one-line form
