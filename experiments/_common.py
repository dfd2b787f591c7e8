"""Shared pieces of the paper-reproduction scripts (paper 4; ``docs/results.md``).

* :class:`CaseFitness`: the simulator as the GP engine's fitness seam, with a cache of
  programs already evaluated (the nominal simulator is deterministic and ignores the
  generation, so an identical program always gets identical results: copies made by
  reproduction, or crossovers that swap identical subtrees, are not simulated twice) and
  the per-individual extras the scripts need (survival, R_s, both success criteria).
* :func:`run_gp_job`: one GP run as a task (a JSON-able dict of inputs -> a JSON-able
  summary), and :func:`run_jobs`, which runs a list of such tasks on Dask through
  :mod:`gprobot.runner` (one cached file per finished task).
* the statistics the scripts report (Wilson and Clopper-Pearson intervals, Fisher's exact
  test), from ``scipy.stats``.
* argument parsing and JSON output shared by every script.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:          # run as `python experiments/x.py` from anywhere
    sys.path.insert(0, str(ROOT))

FIGURES = ROOT / "figures"
INDIVIDUALS = Path(__file__).resolve().parent / "individuals"

from gprobot.fitness import CIRCLING_RS, strict_success  # noqa: E402,F401  (one definition of a circler; scripts read C.CIRCLING_RS)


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
        from gprobot.fitness import FitnessResult
        from gprobot.outcome import REASON_TIME
        survival, reason, raw_case, rs = self.evaluate(population)
        success = np.all(reason == REASON_TIME, axis=1)
        strict = strict_success(success, rs)
        return FitnessResult(raw=raw_case.mean(axis=1), extras={
            "survival_s": survival.mean(axis=1), "min_survival_s": survival.min(axis=1),
            "rs": rs.mean(axis=1), "max_rs": rs.max(axis=1),
            "success": success, "success_strict": strict})


def describe_program(sim, program: str) -> dict:
    """Per-case outcome of one program (JSON-able)."""
    from gprobot import tree
    res = sim.evaluate_cases(tree.Population.from_sexprs([program]))
    from gprobot.fitness import adjusted
    from gprobot.outcome import SIM_REASONS
    rs = res.unbalanced_turning[0]
    success = bool(res.success[0])
    return {
        "program": program,
        "size": int(tree.size(tree.parse(program))),
        "depth": int(tree.depth(tree.parse(program))),
        "raw": float(res.raw[0]), "adjusted": float(adjusted(res.raw[0])),
        "survival_s": [float(x) for x in res.survival_s[0]],
        "reason": [SIM_REASONS[int(r)] for r in res.reason[0]],
        "rs": [float(x) for x in rs],
        "raw_case": [float(x) for x in res.raw_case[0]],
        "success": success,
        "success_strict": bool(strict_success(success, rs)),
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
        # the checkout this process imported gprobot from (on a cluster: the worker's own)
        root = Path(gprobot.sim.simulator.__file__).resolve().parents[2]
        h = hashlib.sha256()
        for pattern in _CODE_FILES:
            for f in sorted(root.glob(pattern)):
                h.update(f.relative_to(root).as_posix().encode())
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


def gp_job_key(job: dict) -> str:
    """The cache file name of a GP run (as the committed caches under figures/runs/ use)."""
    return (f"{job['world']}_{job['fitness']}_c{job['cases']}_p{job['population']}"
            f"_g{job['generations']}_t{job.get('time_limit_s') or 300}_s{job['seed']}")


def run_jobs(jobs: Sequence[dict], workers: int | None, cache_dir: Path | None, desc: str,
             fn: Callable[[dict], dict] = run_gp_job, key: Callable[[dict], str] | None = None,
             scheduler: str | None = None, store=None, unit: str = "run",
             weight: Callable[[dict], int] | None = None) -> list:
    """Run independent jobs on Dask (:func:`gprobot.runner.run_tasks`); results in job order.

    Each job is a dict of its inputs (seeded by them); finished jobs are cached one file each
    under ``cache_dir`` (named by ``key``, default :func:`gp_job_key` for GP runs), so a stopped full run
    resumes where it was.  ``workers``: processes of the local cluster (None: one per core);
    ``scheduler``: an existing cluster's address (or ``$GPROBOT_SCHEDULER``), or ``inline``.
    One numba thread per job.  A failing job is reported with its inputs after the others.
    """
    from gprobot import runner
    key = key or (gp_job_key if fn is run_gp_job else runner.task_key)
    return runner.run_tasks(fn, jobs, cache=cache_dir, key=key, store=store or runner.JSON,
                            desc=desc, unit=unit, weight=weight, scheduler=scheduler, workers=workers,
                            threads=1)


def cached_results(jobs: Sequence[dict], cache_dir: Path, key: Callable[[dict], str] | None = None,
                   store=None) -> list:
    """The cached results of the jobs that have finished (for ``--no-run``), in job order."""
    from gprobot import runner
    got = runner.load_cached(jobs, cache_dir, key=key or gp_job_key, store=store or runner.JSON)
    return [r for r in got if r is not None]


# --------------------------------------------------------------------------- statistics
def wilson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for k successes in n trials (scipy's ``binomtest``)."""
    if n == 0:
        return (0.0, 1.0)
    from scipy.stats import binomtest
    ci = binomtest(int(k), int(n)).proportion_ci(confidence, method="wilson")
    return (max(0.0, float(ci.low)), min(1.0, float(ci.high)))


def clopper_pearson(k: int, n: int, alpha: float = 0.05) -> tuple[float, float]:
    """Exact (Clopper-Pearson) interval for k successes in n trials (scipy's ``binomtest``)."""
    if n == 0:
        return (0.0, 1.0)
    from scipy.stats import binomtest
    ci = binomtest(int(k), int(n)).proportion_ci(1.0 - alpha, method="exact")
    return (float(ci.low), float(ci.high))


def fisher_exact(a: int, b: int, c: int, d: int) -> float:
    """Two-sided Fisher exact p-value for the 2x2 table [[a, b], [c, d]] (scipy)."""
    from scipy.stats import fisher_exact as fisher
    return float(fisher([[int(a), int(b)], [int(c), int(d)]], alternative="two-sided").pvalue)


#: seed of the permutation tests' Monte Carlo resampling (used only where the exact test has more
#: than 100,000 splits), so that a re-summary of the same results gives the same p
PERMUTATION_SEED = 0


def permutation_p(x, y) -> float:
    """Two-sided permutation p of the difference of means of two independent samples (scipy's
    ``permutation_test``; exact up to 100,000 splits, else 100,000 seeded resamples)."""
    import numpy as np
    from scipy.stats import permutation_test
    x, y = np.asarray(x, float), np.asarray(y, float)
    if np.ptp(np.concatenate([x, y])) == 0:
        return 1.0
    return float(permutation_test((x, y), lambda a, b: np.mean(a) - np.mean(b), n_resamples=100_000,
                                  alternative="two-sided", random_state=PERMUTATION_SEED).pvalue)


def paired_p(d) -> float:
    """Two-sided sign-flip permutation p of the mean of paired differences (scipy; exact up to 16
    pairs, else 100,000 seeded resamples)."""
    import numpy as np
    from scipy.stats import permutation_test
    d = np.asarray(d, float)
    if not np.any(d):
        return 1.0
    return float(permutation_test((d,), np.mean, permutation_type="samples", n_resamples=100_000,
                                  alternative="two-sided", random_state=PERMUTATION_SEED).pvalue)


def count_summary(k: int, n: int, paper_k: int | None = None, paper_n: int | None = None) -> dict:
    """A count with its intervals and, if given, the comparison with the paper's count."""
    out = {"k": int(k), "n": int(n), "wilson95": wilson(k, n), "clopper_pearson95": clopper_pearson(k, n)}
    if paper_k is not None and paper_n is not None:
        out["paper_k"], out["paper_n"] = int(paper_k), int(paper_n)
        out["paper_clopper_pearson95"] = clopper_pearson(paper_k, paper_n)
        out["fisher_p_vs_paper"] = fisher_exact(k, n - k, paper_k, paper_n - paper_k)
    return out


# --------------------------------------------------------------------------- CLI + output
def parser(description: str, cluster: bool = False) -> argparse.ArgumentParser:
    """The options every script shares; ``cluster=True`` for scripts that run on
    :mod:`gprobot.runner` (``--workers`` then sizes the local Dask cluster, and
    ``--scheduler`` names an existing one)."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--seed", type=int, default=1, help="base seed (run r uses seed + r); default 1")
    p.add_argument("--quick", action="store_true",
                   help="tiny smoke-test settings (CI); the numbers mean nothing; writes *_quick files")
    if cluster:
        p.add_argument("--workers", type=_positive_int, default=None,
                       help="worker processes of the local Dask cluster (default: one per core)")
        p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="run on an existing Dask cluster (tcp://HOST:PORT; default $GPROBOT_SCHEDULER, "
                            "else a local cluster; 'inline': in this process, no Dask); docs/cluster.md")
    else:
        p.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    p.add_argument("--out", type=Path, default=FIGURES, help="output folder (default figures/)")
    return p


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return n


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
    from gprobot.runner import json_default
    path.write_text(json.dumps(doc, indent=1, default=json_default) + "\n")
    return path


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
