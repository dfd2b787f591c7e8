"""The GP engine: Koza-style generational tree GP over prefix arrays.

What it does (paper 4; Koza 1992 where the paper is silent; details and
sources in ``docs/gp.md``):

* the initial population is Koza's ramped half-and-half over depths 2..6
  (:func:`ramped_half_and_half`), duplicates redrawn;
* each generation is evaluated as one batch by a *fitness function*
  ``fitness(population, generation) -> FitnessResult | raw array``; the
  simulator, a real robot or a remote pool plug in here.  Raw fitness is
  minimised, adjusted fitness is ``1 / (1 + raw)``;
* the next generation is bred with tournament selection (size 7) and
  crossover / reproduction / mutation chosen with probability 85 / 10 / 5 %;
  no operator yields a tree deeper than ``GPConfig.max_depth`` (17, Koza's
  edge-counting depth, see :mod:`gprobot.tree`);
* after every generation a checkpoint and the records (``stats.jsonl``,
  ``best.sexpr``) are written atomically, so a killed run resumes to exactly
  the result of an uninterrupted one.

All randomness comes from ONE ``numpy.random.Generator`` (PCG64 seeded with a
``SeedSequence``) that is passed explicitly as ``rng`` to every operator; no
module-global random state, and nothing feeds the generator from an unordered
container (a set's order depends on hashing, which would make a run depend on
more than its seed).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numba
import numpy as np

from . import checkpoint as ckpt
from . import errors, tree
from .fitness import FitnessFunction, FitnessResult, adjusted
from .config import GPConfig, to_dict

_N_FUNCTIONS = len(tree.FUNCTIONS)          # IFLTE, PROGN2 are opcodes 0, 1
_N_TERMINALS = len(tree.TERMINALS)          # opcodes 2..13
_N_PRIMITIVES = _N_FUNCTIONS + _N_TERMINALS
_FIRST_TERMINAL = tree.FL
_ARITY = tree.ARITY.astype(np.int64)
assert tree.FUNCTIONS == tuple(range(_N_FUNCTIONS)) and tree.TERMINALS[0] == _N_FUNCTIONS

OPERATORS = ("crossover", "reproduction", "mutation")
_UNIFORMS_FIRST = 256          # uniforms drawn for a random tree before it asks for more (fixes the stream)


def make_rng(seed: int) -> np.random.Generator:
    """The run's one generator: ``Generator(PCG64(SeedSequence(seed)))``."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise errors.UsageError(f"the seed must be an integer >= 0, got {seed!r}")
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(int(seed))))


# --- measuring: the compiled passes of tree.py (unchecked: children of valid trees are valid) --
def _spans(codes: np.ndarray) -> np.ndarray:
    out = np.empty(len(codes), np.int32)
    tree.spans_kernel(codes, np.array([0, len(codes)], np.int64), out)
    return out


@numba.njit(cache=True)
def _random_tree_kernel(u, max_depth, full, root_function, out):
    """Build one random tree from the uniforms ``u`` (one per node).

    full: functions until ``max_depth``, terminals there.  grow: functions and
    terminals alike below ``max_depth`` (the root from the functions only when
    ``root_function``), terminals at ``max_depth``.  Returns the node count, or
    -1 when ``u`` ran out (the caller draws more and calls again).
    """
    pending = np.empty(3 * max_depth + 2, np.int64)   # depths of nodes still to build
    pending[0] = 0
    sp = 1
    n = 0
    while sp > 0:
        if n >= len(u):
            return -1
        sp -= 1
        d = pending[sp]
        x = u[n]
        if d >= max_depth:
            op = _N_FUNCTIONS + min(int(x * _N_TERMINALS), _N_TERMINALS - 1)
        elif full or (d == 0 and root_function):
            op = min(int(x * _N_FUNCTIONS), _N_FUNCTIONS - 1)
        else:
            op = min(int(x * _N_PRIMITIVES), _N_PRIMITIVES - 1)
        out[n] = op
        n += 1
        for _ in range(_ARITY[op]):
            pending[sp] = d + 1
            sp += 1
    return n


def _random_tree(rng: np.random.Generator, max_depth: int, full_method: bool, root_function: bool) -> np.ndarray:
    if isinstance(max_depth, bool) or not isinstance(max_depth, (int, np.integer)) or max_depth < 0:
        raise ValueError(f"a tree depth must be an integer >= 0, got {max_depth!r}")
    u = rng.random(_UNIFORMS_FIRST)
    while True:
        out = np.empty(len(u), np.uint8)
        n = _random_tree_kernel(u, int(max_depth), full_method, root_function, out)
        if n >= 0:
            return out[:n].copy()
        # ran out: extend the same uniform stream and rebuild (same prefix, same tree start)
        u = np.concatenate([u, rng.random(len(u))])


def full(rng: np.random.Generator, depth: int) -> np.ndarray:
    """Koza's FULL tree: every leaf at exactly ``depth`` (edges); ``depth`` 0 is one terminal."""
    return _random_tree(rng, depth, True, True)


def grow(rng: np.random.Generator, max_depth: int, root_function: bool = True) -> np.ndarray:
    """Koza's GROW tree of depth <= ``max_depth``.

    Below ``max_depth`` each node is drawn uniformly from functions and
    terminals (14 primitives), at ``max_depth`` from the terminals.  With
    ``root_function`` (Koza 1992 6.2, used for the initial population) the
    root is a function, so no tree is a lone terminal; subtree mutation uses
    ``root_function=False`` (ECJ's GROW), so a point may become a terminal.
    """
    return _random_tree(rng, max_depth, False, root_function)


def _depth(codes: np.ndarray) -> int:
    return int(tree.node_depths_kernel(codes).max())


def ramped_half_and_half(rng: np.random.Generator, n: int, min_depth: int = GPConfig.init_min_depth,
                         max_depth: int = GPConfig.init_max_depth,
                         duplicate_retries: int = GPConfig.duplicate_retries) -> tree.Population:
    """Koza's ramped half-and-half: ``n`` trees spread equally over depths min..max.

    Depth ``d`` gets ``n // k`` trees (k = number of depths), the first
    ``n % k`` depths one more; at each depth the first half (rounded up) are
    FULL trees of depth ``d``, the rest GROW trees of depth <= ``d``.  The
    population is in that order (depth-major, full first).  A tree equal to
    one already drawn is redrawn up to ``duplicate_retries`` times, then
    accepted (lil-gp / ECJ's 100 retries), so duplicates appear only when the
    space of small trees is nearly exhausted.
    """
    if not (isinstance(n, (int, np.integer)) and n >= 0):
        raise ValueError(f"n must be an integer >= 0, got {n!r}")
    if not (0 <= min_depth <= max_depth):
        raise ValueError(f"need 0 <= min_depth <= max_depth, got {min_depth}, {max_depth}")
    depths = list(range(min_depth, max_depth + 1))
    k = len(depths)
    seen: set[bytes] = set()          # membership only; never iterated
    programs: list[np.ndarray] = []
    for j, d in enumerate(depths):
        count = n // k + (1 if j < n % k else 0)
        n_full = (count + 1) // 2
        for i in range(count):
            method_full = i < n_full
            for _ in range(duplicate_retries + 1):
                p = full(rng, d) if method_full else grow(rng, d)
                key = p.tobytes()
                if key not in seen:
                    break
            seen.add(key)
            programs.append(p)
    return tree.population_of(programs)


# --- operators -------------------------------------------------------------
def _pick_point(rng: np.random.Generator, codes: np.ndarray, p_internal: float) -> int:
    """Koza's crossover point: an internal node with probability ``p_internal``, else a leaf.

    A tree without internal nodes (a lone terminal) always gives its leaf.
    The coin is drawn in every case, so the RNG stream does not depend on it.
    """
    internal = rng.random() < p_internal
    is_function = codes < _FIRST_TERMINAL
    candidates = np.flatnonzero(is_function) if internal else np.flatnonzero(~is_function)
    if len(candidates) == 0:
        candidates = np.flatnonzero(~is_function)
    return int(candidates[rng.integers(len(candidates))])


def _splice(codes: np.ndarray, spans: np.ndarray, point: int, sub: np.ndarray) -> np.ndarray:
    return np.concatenate([codes[:point], sub, codes[point + spans[point]:]])


def crossover(rng: np.random.Generator, parent1: np.ndarray, parent2: np.ndarray,
              max_depth: int = GPConfig.max_depth,
              p_internal: float = GPConfig.p_internal_point) -> tuple[np.ndarray, np.ndarray]:
    """Koza's subtree crossover: swap one random subtree of each parent.

    Points are chosen with :func:`_pick_point` (90 % internal / 10 % leaf).
    Koza's rule for the depth limit: an offspring deeper than ``max_depth`` is
    replaced by a copy of its respective parent (offspring 1 by parent 1,
    offspring 2 by parent 2); the other offspring is kept.
    """
    return _crossover(rng, parent1, parent2, max_depth, p_internal)[:2]


def _crossover(rng, parent1, parent2, max_depth, p_internal):
    a = np.ascontiguousarray(parent1, dtype=np.uint8)
    b = np.ascontiguousarray(parent2, dtype=np.uint8)
    sa, sb = _spans(a), _spans(b)
    i = _pick_point(rng, a, p_internal)
    j = _pick_point(rng, b, p_internal)
    c1 = _splice(a, sa, i, b[j:j + sb[j]])
    c2 = _splice(b, sb, j, a[i:i + sa[i]])
    rejected = 0
    if _depth(c1) > max_depth:
        c1, rejected = a.copy(), rejected + 1
    if _depth(c2) > max_depth:
        c2, rejected = b.copy(), rejected + 1
    return c1, c2, rejected


def mutation(rng: np.random.Generator, parent: np.ndarray, max_depth: int = GPConfig.max_depth,
             mutation_max_depth: int = GPConfig.mutation_max_depth) -> np.ndarray:
    """Subtree mutation: a uniformly chosen point is replaced by a GROW tree.

    The new subtree has depth <= ``min(mutation_max_depth, max_depth - depth
    of the point)``, so the offspring is never deeper than ``max_depth`` (a
    point at the limit gets a terminal).  The point is uniform over all nodes
    (Koza 1992 6.5.1) and the subtree may be a lone terminal (ECJ's GROW).
    """
    a = np.ascontiguousarray(parent, dtype=np.uint8)
    sa = _spans(a)
    nd = tree.node_depths_kernel(a)
    i = int(rng.integers(len(a)))
    limit = max(0, min(int(mutation_max_depth), int(max_depth) - int(nd[i])))
    sub = grow(rng, limit, root_function=False)
    child = _splice(a, sa, i, sub)
    if _depth(child) > max_depth:      # only possible when the parent already was too deep
        return a.copy()
    return child


def reproduction(parent: np.ndarray) -> np.ndarray:
    """Koza's reproduction: an unchanged copy (a new array, never an alias)."""
    return np.array(parent, dtype=np.uint8, copy=True)


def tournament(rng: np.random.Generator, raw: np.ndarray, size: int = GPConfig.tournament_size) -> int:
    """Tournament selection on raw fitness (minimised).

    ``size`` contestants are drawn uniformly with replacement; the one with the
    smallest raw fitness wins, a tie going to the first drawn.
    """
    idx = rng.integers(0, len(raw), size=size)
    return int(idx[int(np.argmin(raw[idx]))])


@dataclass(frozen=True)
class BreedResult:
    """The next generation and how it was made."""

    population: tree.Population
    operations: dict            # operator name -> number of times it was chosen
    depth_rejections: int       # crossover offspring replaced by a parent (Koza's depth rule)
    elites: int


def breed(rng: np.random.Generator, population: tree.Population, raw: np.ndarray,
          config: GPConfig) -> BreedResult:
    """Breed the next generation of exactly ``config.population`` trees.

    The best ``config.elitism`` trees (lowest raw, ties to the lower index) are
    copied first.  Then, until the generation is full, one operator is chosen
    with probabilities (p_crossover, p_reproduction, p_mutation): crossover of
    two tournament winners yields two offspring (the second is dropped when
    only one place is left), reproduction copies a winner, mutation mutates a
    copy of a winner.  The operator is drawn per operation (as ECJ and lil-gp
    do), so a little over 85 % of the offspring come from crossover.
    """
    raw = np.asarray(raw, dtype=np.float64)
    n_target = config.population
    out: list[np.ndarray] = []
    if config.elitism:
        for i in np.argsort(raw, kind="stable")[:config.elitism]:
            out.append(reproduction(population.program(int(i))))
    counts = {name: 0 for name in OPERATORS}
    rejections = 0
    p_cx = config.p_crossover
    p_rep = config.p_crossover + config.p_reproduction
    while len(out) < n_target:
        r = rng.random()
        if r < p_cx:
            counts["crossover"] += 1
            a = population.program(tournament(rng, raw, config.tournament_size))
            b = population.program(tournament(rng, raw, config.tournament_size))
            c1, c2, rej = _crossover(rng, a, b, config.max_depth, config.p_internal_point)
            rejections += rej
            out.append(c1)
            if len(out) < n_target:
                out.append(c2)
        elif r < p_rep:
            counts["reproduction"] += 1
            out.append(reproduction(population.program(tournament(rng, raw, config.tournament_size))))
        else:
            counts["mutation"] += 1
            parent = population.program(tournament(rng, raw, config.tournament_size))
            out.append(mutation(rng, parent, config.max_depth, config.mutation_max_depth))
    return BreedResult(tree.population_of(out), counts, rejections, config.elitism)


def _evaluate(fitness: FitnessFunction, population: tree.Population, generation: int) -> FitnessResult:
    out = fitness(population, generation)
    if not isinstance(out, FitnessResult):
        out = FitnessResult(np.asarray(out))
    n = len(population)
    raw = np.asarray(out.raw, dtype=np.float64)
    if raw.shape != (n,):
        raise ValueError(f"fitness returned raw fitness of shape {raw.shape} for {n} individuals")
    if np.isnan(raw).any():
        raise ValueError(f"fitness returned NaN raw fitness for individual(s) {np.flatnonzero(np.isnan(raw))[:10].tolist()}")
    extras = {}
    for name in sorted(out.extras):
        arr = np.asarray(out.extras[name])
        if arr.shape != (n,):
            raise ValueError(f"fitness extra {name!r} has shape {arr.shape} for {n} individuals")
        extras[name] = arr
    return FitnessResult(raw.copy(), extras)


def generation_stats(generation: int, population: tree.Population, result: FitnessResult,
                     depths: np.ndarray | None = None) -> dict:
    """The per-generation record (one line of ``stats.jsonl``), JSON-able."""
    raw = result.raw
    best = int(np.argmin(raw))
    sizes = population.sizes()
    if depths is None:
        depths = tree.program_depths(population)
    stats = {
        "generation": int(generation),
        "best_raw": float(raw[best]),
        "best_adjusted": float(adjusted(raw[best])),
        "mean_raw": float(raw.mean()),
        "mean_adjusted": float(adjusted(raw).mean()),
        "mean_size": float(sizes.mean()),
        "mean_depth": float(depths.mean()),
        "max_size": int(sizes.max()),
        "best_index": best,
        "best_size": int(sizes[best]),
        "best_depth": int(depths[best]),
        "best_program": population.sexpr(best),
    }
    for name, arr in result.extras.items():
        stats[f"mean_{name}"] = float(np.asarray(arr, dtype=np.float64).mean())
        stats[f"best_{name}"] = _json_scalar(arr[best])
    return stats


def _json_scalar(x):
    x = np.asarray(x).item()
    return x if isinstance(x, (bool, int)) else float(x)


# --- a run -----------------------------------------------------------------------
@dataclass(frozen=True)
class RunResult:
    """The outcome of :func:`run`."""

    best_program: str           # s-expression of the best-so-far program
    best_codes: np.ndarray
    best_raw: float
    best_adjusted: float
    best_generation: int        # the generation in which it was first found
    history: tuple              # one stats dict per generation (as in stats.jsonl)
    generations: int            # generations evaluated in all (this and earlier sessions)
    seed: int
    already_finished: bool = False   # resume found nothing left to do
    out_dir: Path | None = None
    champion: "Champion | None" = None   # champion validation's pick (None: validation off)


@dataclass(frozen=True)
class Champion:
    """Champion validation: the run's pick on validation fitness cases (``docs/gp.md``).

    ``candidates`` are the best so far (first) and the last generation's top
    ``GPConfig.validation_candidates`` distinct programs by training raw
    fitness, in that order; ``training_raw`` and ``validation_raw`` are theirs.
    ``index`` is the pick: the lowest validation raw, a tie to the lower
    training raw, then to the earlier candidate.
    """

    program: str
    codes: np.ndarray
    validation_raw: float       # the champion's raw fitness on the validation cases
    training_raw: float         # ... and on the training cases
    index: int                  # its place among the candidates (0: the best so far)
    candidates: tuple           # s-expressions
    training_raw_all: np.ndarray
    validation_raw_all: np.ndarray
    validation_cases: int       # N (-1: not given)
    seconds: float              # wall time of the validation

    def to_json(self) -> dict:
        return {"program": self.program, "validation_raw": self.validation_raw, "training_raw": self.training_raw,
                "index": self.index, "is_best_so_far": self.index == 0, "validation_cases": self.validation_cases,
                "seconds": self.seconds,
                "candidates": [{"program": p, "training_raw": float(t), "validation_raw": float(v)}
                               for p, t, v in zip(self.candidates, self.training_raw_all, self.validation_raw_all)]}


def champion_candidates(population: tree.Population, raw: np.ndarray, best_codes: np.ndarray,
                        best_raw: float, k: int) -> tuple[list[np.ndarray], np.ndarray]:
    """The best so far, then the top ``k`` distinct programs of ``population`` by raw (ties: lower index).

    A program equal to one already listed is skipped (its training fitness is the same).
    """
    programs, train, seen = [np.asarray(best_codes, np.uint8)], [float(best_raw)], {np.asarray(best_codes, np.uint8).tobytes()}
    for i in np.argsort(np.asarray(raw, np.float64), kind="stable"):
        if len(programs) > k:
            break
        p = population.program(int(i))
        key = p.tobytes()
        if key not in seen:
            seen.add(key)
            programs.append(p.copy())
            train.append(float(raw[i]))
    return programs, np.array(train)


def pick_champion(training_raw: np.ndarray, validation_raw: np.ndarray) -> int:
    """The candidate with the lowest validation raw; a tie to the lower training raw, then the earlier one."""
    v, t = np.asarray(validation_raw, np.float64), np.asarray(training_raw, np.float64)
    return int(np.lexsort((np.arange(len(v)), t, v))[0])


def validate_champion(validation: FitnessFunction, population: tree.Population, raw: np.ndarray,
                      best_codes: np.ndarray, best_raw: float, k: int, generation: int,
                      validation_cases: int = -1) -> Champion:
    """Re-evaluate the candidates (:func:`champion_candidates`) on ``validation``, one batch; pick the champion."""
    import time
    t0 = time.perf_counter()
    programs, train = champion_candidates(population, raw, best_codes, best_raw, k)
    cand = tree.population_of(programs)
    val = _evaluate(validation, cand, generation).raw
    i = pick_champion(train, val)
    return Champion(tree.to_sexpr(programs[i]), programs[i], float(val[i]), float(train[i]), i,
                    tuple(tree.to_sexpr(p) for p in programs), train, val, int(validation_cases),
                    time.perf_counter() - t0)


def _write_records(out_dir: Path, history: Sequence[dict], best_sexpr: str) -> None:
    lines = "".join(json.dumps(h, sort_keys=False) + "\n" for h in history)
    ckpt.atomic_write_text(out_dir / "stats.jsonl", lines)
    ckpt.atomic_write_text(out_dir / "best.sexpr", best_sexpr + "\n")


def _json_normal(obj: Any) -> Any:
    return json.loads(json.dumps(obj))


def _check_resumable(state: ckpt.Checkpoint, config: GPConfig, seed: int, settings, path: Path) -> None:
    saved, asked = to_dict(state.config), to_dict(config)
    diff = sorted(k for k in saved if k != "generations" and saved[k] != asked.get(k))
    if diff:
        shown = ", ".join(f"{k}: checkpoint {saved[k]!r} vs now {asked.get(k)!r}" for k in diff)
        raise errors.UsageError(f"{path}: checkpoint config does not match this run ({shown})",
                                hint="resume with the run's own settings, or start a new run in another directory")
    if config.generations < state.generation + 1:
        raise errors.UsageError(f"{path}: the run has already evaluated {state.generation + 1} generations, "
                                f"more than the {config.generations} asked for")
    if int(seed) != state.seed:
        raise errors.UsageError(f"{path}: checkpoint seed {state.seed} does not match seed {seed}")
    if settings is not None and _json_normal(settings) != state.settings:
        raise errors.UsageError(f"{path}: checkpoint settings differ from this run's settings",
                                hint="resume with the settings stored in the checkpoint (pass settings=None)")


def run(config: GPConfig, fitness: FitnessFunction, seed: int, out_dir: Path | str | None = None,
        resume: bool = False, progress: Callable[[int, dict], None] | None = None,
        settings: dict | None = None, validation: FitnessFunction | None = None) -> RunResult:
    """Run GP for ``config.generations`` generations; the best-so-far program wins.

    Loop: P0 = ramped half-and-half; for each generation g: evaluate P_g, record
    statistics, update the best so far, checkpoint and write the records, call
    ``progress(g, stats)``, breed P_{g+1} unless g is the last.

    ``out_dir`` (None: nothing written) receives ``stats.jsonl``,
    ``best.sexpr`` and ``checkpoint.npz``; a directory that already holds a
    checkpoint is refused unless ``resume``.  ``resume=True`` continues the run
    in ``out_dir`` and ends with exactly the result of an uninterrupted run; a
    finished run is reported (``already_finished``), and one resumed with more
    ``generations`` is extended.  ``settings`` (JSON-able, opaque: the CLI's
    environment, fitness cases, ...) is stored in the checkpoint; on resume,
    None means "the stored ones".

    Champion validation (``config.validation_cases`` > 0): after the last
    generation, ``validation`` (the same simulator on that many validation
    fitness cases, never training ones) re-evaluates the best so far and the
    last generation's top ``config.validation_candidates``; the result's
    ``champion`` is the best of them on validation (written to
    ``champion.sexpr`` and ``validation.json``).  It is a pure function of the
    final checkpoint, so a resumed run picks the same champion.
    """
    if not isinstance(config, GPConfig):
        raise TypeError(f"config must be a GPConfig, got {type(config).__name__}")
    if config.validation_cases and validation is None:
        raise ValueError("config.validation_cases > 0 needs a validation fitness function")
    rng = make_rng(seed)
    path = None
    if out_dir is not None:
        out_dir = Path(out_dir)
        path = out_dir / ckpt.FILENAME
    if settings is not None:
        try:
            settings = _json_normal(settings)
        except (TypeError, ValueError) as exc:
            raise errors.UsageError(f"run settings must be JSON-able: {exc}") from None

    if resume:
        if path is None:
            raise errors.UsageError("resume needs the run's output directory")
        state = ckpt.load(path)
        _check_resumable(state, config, seed, settings, path)
        settings = state.settings
        rng.bit_generator.state = state.rng_state
        history = [dict(h) for h in state.history]
        best_codes, best_raw, best_gen = state.best_codes, state.best_raw, state.best_generation
        _write_records(out_dir, history, tree.to_sexpr(best_codes))  # repair a crash between writes
        start = state.generation + 1
        if start >= config.generations:
            champion = _champion(config, validation, state.population, state.raw, best_codes, best_raw,
                                 state.generation, out_dir)
            return RunResult(tree.to_sexpr(best_codes), best_codes, best_raw, float(adjusted(best_raw)),
                             best_gen, tuple(history), start, int(seed), True, out_dir, champion)
        population = breed(rng, state.population, state.raw, config).population
    else:
        if path is not None:
            if path.exists():
                raise errors.UsageError(f"{out_dir} already holds a run ({ckpt.FILENAME})",
                                        hint="resume it, or choose another output directory")
            out_dir.mkdir(parents=True, exist_ok=True)
        history = []
        best_codes, best_raw, best_gen = None, math.inf, -1
        start = 0
        population = ramped_half_and_half(rng, config.population, config.init_min_depth,
                                          config.init_max_depth, config.duplicate_retries)

    for g in range(start, config.generations):
        result = _evaluate(fitness, population, g)
        stats = generation_stats(g, population, result)
        if best_codes is None or stats["best_raw"] < best_raw:
            best_codes = population.program(stats["best_index"]).copy()
            best_raw, best_gen = stats["best_raw"], g
        stats["best_so_far_raw"] = float(best_raw)
        stats["best_so_far_adjusted"] = float(adjusted(best_raw))
        stats["best_so_far_generation"] = int(best_gen)
        history.append(stats)
        if path is not None:
            ckpt.save(path, ckpt.Checkpoint(
                generation=g, population=population, raw=result.raw,
                rng_state=rng.bit_generator.state, history=tuple(history),
                best_codes=best_codes, best_raw=float(best_raw), best_generation=best_gen,
                config=config, seed=int(seed), settings=settings))
            _write_records(out_dir, history, tree.to_sexpr(best_codes))
        if progress is not None:
            progress(g, stats)
        if g + 1 < config.generations:
            population = breed(rng, population, result.raw, config).population

    champion = _champion(config, validation, population, result.raw, best_codes, best_raw,
                         config.generations - 1, out_dir)
    return RunResult(tree.to_sexpr(best_codes), best_codes, float(best_raw), float(adjusted(best_raw)),
                     best_gen, tuple(history), config.generations, int(seed), False, out_dir, champion)


def _champion(config, validation, population, raw, best_codes, best_raw, generation, out_dir) -> Champion | None:
    if not config.validation_cases:
        return None
    champ = validate_champion(validation, population, raw, best_codes, best_raw,
                              config.validation_candidates, generation, config.validation_cases)
    if out_dir is not None:
        ckpt.atomic_write_text(out_dir / "validation.json", json.dumps(champ.to_json(), indent=1) + "\n")
        ckpt.atomic_write_text(out_dir / "champion.sexpr", champ.program + "\n")
    return champ
