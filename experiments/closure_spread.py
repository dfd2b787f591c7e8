"""How far a held-out fitness gap can close: the pseudo-reality's own spread (docs/gap.md).

The held-out closure compares ONE logged run with one re-run of the corrected simulator.
Some controllers' fitness moves a lot with millimetres: ``(IFLTE FR FL TL TR)`` steers so
that FR ~ FL, and under a 4-group ring a tie decided by a millimetre is held for several
periods, so the run settles into one of two turning patterns (raw fitness ~0.05 or ~0.27).
For each case of the foreign validation plan this script records its logs as
``gap_blind_validation.py`` does (same plan, seeds, controllers, 2 runs x 120 s), diagnoses
them, and reruns every held-out log from start poses moved by N(0, sigma) in x, y and
heading (``--draws``): in the foreign generator itself, in the corrected simulator (the
diagnosed spec) and in the nominal one.  The mean |raw fitness - the logged one| over draws
is what each predicts on average when the start is known to a millimetre; the generator's
own number is what a perfect simulator would still show.

    python experiments/closure_spread.py --cases 10,15,23          # the 4-group rings
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import gap_blind_validation as V  # noqa: E402  (same directory)
from gprobot import fitness, tree  # noqa: E402
from gprobot.errors import UsageError  # noqa: E402
from gprobot.foreign import effects as foreign_fx  # noqa: E402
from gprobot.foreign import generate  # noqa: E402
from gprobot.foreign import generator as G  # noqa: E402
from gprobot.gap import diagnosis, replay  # noqa: E402
from gprobot.interpreter import Program  # noqa: E402
from gprobot.sim import effects as fx_mod  # noqa: E402

RUNS, T = 2, 120.0                      # gap_blind_validation.py's full setting


def _raw(survival_s, rotation_rad, turn_rate):
    return fitness.case_raw_fitness(survival_s, rotation_rad, fitness.fitness_code("sqrt"), T, turn_rate)


def sim_raws(ls: replay.LogSet, fx: np.ndarray, j: int, moves: np.ndarray) -> np.ndarray:
    """Raw fitness of log j's controller re-run in gprobot's simulator from each moved start."""
    n = len(moves)
    pop = tree.Population.from_programs([ls.programs[j].codes])
    starts = np.ascontiguousarray(ls.logs[j].start_pose + moves)
    surv, rot = np.zeros(n), np.zeros(n)
    reason, steps = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    path = np.zeros((n, int(ls.rp[replay.kernel.RP_STEPS]) + 1, 3))
    replay.resimulate(pop.codes, pop.spans, pop.offsets, np.zeros(n, dtype=np.int64), ls.world.arrays, starts,
                      ls.rp, ls.bearings, fx, 0, np.full(n, j, dtype=np.int64), surv, rot, reason, steps, path)
    return np.array([_raw(surv[q], rot[q], ls.robot.turn_rate_rps) for q in range(n)])


def foreign_raws(case_seed: int, spec: str, p: int, r: int, moves: np.ndarray, world) -> np.ndarray:
    """Raw fitness of log (p, r) re-run in the foreign generator itself from each moved start."""
    prog = Program.parse(V.PROGS[p])
    pose0 = G.start_pose(world, case_seed, r)
    odo = G.nuisances(case_seed, p, r, None)
    out = []
    for d in moves:
        res = G.simulate(prog, world, pose0 + d, foreign_fx.parse_spec(spec), int(round(T / 0.1)),
                         G._run_key(case_seed, p, r), odo)
        th = res["pose"][:, 2]
        rot = float(np.unwrap(th)[-1] - th[0] + res["turn"][-1] * 0.1)
        out.append(_raw(res["t_end"], rot, G.C.TURN_RATE_RPS))
    return np.array(out)


def case_spread(i: int, seed: int, draws: int, sigma_m: float, sigma_rad: float) -> dict:
    case = V.foreign_plan(False, seed)[i]
    with tempfile.TemporaryDirectory() as tmp:
        logs = Path(tmp) / f"case{i:03d}"
        generate(V.PROGS, case["spec"], RUNS, logs, seed=seed * 1000 + i, time_limit_s=T,
                 truth_path=Path(tmp) / "truth.json")
        doc = diagnosis.diagnose([logs], seed=seed).doc
        ls = replay.load_logs([logs])
    held = [ls.names.index(h) for h in doc["closure"]["heldout_logs"]]
    moves = np.random.default_rng([seed, i, 0x5B]).normal(size=(draws, 3)) * [sigma_m, sigma_m, sigma_rad]
    logged = replay.behaviour(ls, fx_mod.pack(()), held).log_raw
    fx1 = fx_mod.pack(fx_mod.parse_spec(doc["spec"] or "none"))
    per_log = []
    for q, j in enumerate(held):
        name = ls.names[j]
        p, r = int(name[5:7]), int(name[9:12])
        real = foreign_raws(seed * 1000 + i, case["spec"], p, r, moves, G.load_environment("corridor"))
        per_log.append({"log": name, "logged_raw": float(logged[q]),
                        "reality": float(np.abs(real - logged[q]).mean()),
                        "corrected": float(np.abs(sim_raws(ls, fx1, j, moves) - logged[q]).mean()),
                        "nominal": float(np.abs(sim_raws(ls, fx_mod.pack(()), j, moves) - logged[q]).mean())})
    lv = doc["closure"]["levels"]["fitness_gap"]
    return {"case": i, "truth": case["spec"], "spec": doc["spec"], "heldout_logs": doc["closure"]["heldout_logs"],
            "fitness_gap_one_run": {"before": lv["before"], "after": lv["after"]},
            "fitness_gap_over_moved_starts": {k: float(np.mean([d[k] for d in per_log]))
                                              for k in ("reality", "nominal", "corrected")},
            "per_log": per_log}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--cases", default="10,15,23", help="cases of the foreign plan (default the 4-group rings)")
    ap.add_argument("--seed", type=int, default=0, help="the validation's seed (default 0)")
    ap.add_argument("--draws", type=int, default=16, help="moved starts per held-out log (default 16)")
    ap.add_argument("--sigma-m", type=float, default=1e-3, help="start moved by N(0, this) in x and y (m)")
    ap.add_argument("--sigma-rad", type=float, default=1e-3, help="... and in heading (rad)")
    ap.add_argument("--out", help="write the results as JSON here")
    a = ap.parse_args(argv)
    try:
        cases = [int(c) for c in a.cases.split(",")]
        n = len(V.foreign_plan(False, a.seed))
        if any(c < 0 or c >= n for c in cases) or a.draws < 1:
            raise ValueError
    except ValueError:
        raise UsageError(f"--cases takes case numbers 0..{len(V.foreign_plan(False, a.seed)) - 1} "
                         "separated by commas, --draws a positive integer") from None
    out = []
    for i in tqdm(cases, desc="cases", unit="case", file=sys.stderr):
        r = case_spread(i, a.seed, a.draws, a.sigma_m, a.sigma_rad)
        out.append(r)
        g, m = r["fitness_gap_one_run"], r["fitness_gap_over_moved_starts"]
        print(f"case {i} {r['truth']}: held-out fitness gap, one run {g['before']:.3f} -> {g['after']:.3f}; "
              f"over {a.draws} moved starts: the reality itself {m['reality']:.3f}, "
              f"nominal {m['nominal']:.3f} -> corrected {m['corrected']:.3f}", flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps({"draws": a.draws, "sigma_m": a.sigma_m, "sigma_rad": a.sigma_rad,
                                           "cases": out}, indent=1))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
