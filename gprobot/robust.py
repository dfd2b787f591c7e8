"""Robust evaluation: one individual across a set of simulator configurations (seed 003's evaluation across 27 simulators; docs/robust.md).

A *configuration* is a tuple of effects (``gprobot.sim.effects``) switched on in
the simulator; a *configuration set* is what ``gprobot evolve --robust SPEC``
evaluates every individual in.  :class:`RobustFitness` holds one
:class:`~gprobot.sim.simulator.Simulator` per configuration (each with its own
behavioural memo and program cache; all with the same noise seed and, by default,
the same fitness-case start poses: ``RobustConfig.poses``), evaluates the population in each with the batched kernel and
aggregates the per-configuration raw fitnesses by a rule.

SPEC (``docs/robust.md`` has the full grammar and the reasons):

* ``grid:EFFECT:param=v1|v2|...[,param=...];EFFECT:...`` - every combination
  (the product) of the listed values, e.g. 3 effects x 3 magnitudes = 27
  configurations as in seed 003;
* ``random:N:EFFECT:param=lo..hi[,param=...];...`` - N configurations drawn
  uniformly (domain randomisation) from the run's seed, once for the run; a
  value may be a number, a range ``lo..hi`` or alternatives ``a|lo..hi|...``;
* ``PATH.json[:N]`` - N draws (default :data:`DEFAULT_DIAGNOSIS_DRAWS`) from a
  ``gprobot diagnose --json`` document: each fitted magnitude from a normal at
  its value and 1-sigma uncertainty, clipped to the effect's range; effects the
  diagnosis could not tell apart (``ambiguous_with``) are switched on in half of
  the draws at magnitudes drawn from the blind-validation ranges; when the
  diagnosis used a learned effect (``model_used == "learned"``: the library left
  a part unexplained, ``docs/learned.md``), every draw carries it on top of the
  fitted part (its file, ``learned.file``, read relative to the diagnosis file);
* ``SPEC & SPEC`` - the union of several sets.

Parameters not named keep the effect's defaults (as in ``--effects``).  The
configurations are drawn once, from the seed, and never redrawn: the fitness
stays a pure function of the program (so the memo and the program cache apply,
best-so-far comparisons across generations are fair, and ``--resume`` repeats a
run exactly).  The resolved configurations are stored with the run's settings
(:func:`to_json` / :func:`from_json`), so a resume never re-reads a diagnosis file.

Rules (raw fitness is minimised): ``mean``; ``worst`` (the largest raw);
``qP`` (0 <= P <= 1): the performance that a fraction P of the configurations
falls below, i.e. the (1 - P) quantile of the raw fitnesses (linear
interpolation): ``q0`` = worst, ``q0.5`` = median, ``q1`` = best.
"""
from __future__ import annotations

import dataclasses
import itertools
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import UsageError
from .fitness import FitnessResult
from .sim import effects as fx

#: the default aggregation rule (``docs/robust.md`` says why)
DEFAULT_RULE = "q0.25"
#: draws from a diagnosis when the spec gives no ``:N``
DEFAULT_DIAGNOSIS_DRAWS = 8
#: most configurations a set may hold (each is a full simulation of the population)
MAX_CONFIGURATIONS = 1000
#: the memo budget shared by all configurations of a run (MB), as one plain Simulator's default
MEMO_MB_TOTAL = 256.0
#: the smallest memo budget of one configuration (MB)
MEMO_MB_MIN = 8.0
#: share of diagnosis draws that switch on each effect the diagnosis could not rule out
AMBIGUOUS_SHARE = 0.5

Configuration = tuple  # tuple[fx.Effect, ...]


# --------------------------------------------------------------------------- rules
def parse_rule(rule: str) -> float | str:
    """``"mean"``, ``"worst"`` or the level P of ``"qP"`` (a float in [0, 1]); UsageError otherwise."""
    r = (rule or "").strip().lower()
    if r in ("mean", "worst"):
        return r
    m = re.fullmatch(r"q(\d*\.?\d+)", r)
    if m:
        p = float(m.group(1))
        if 0.0 <= p <= 1.0:
            return p
    raise UsageError(f"bad robust rule {rule!r}; use mean, worst or qP with 0 <= P <= 1 (e.g. q0.25)")


def aggregate(raw_per_config: np.ndarray, rule: str = DEFAULT_RULE) -> np.ndarray:
    """Aggregate raw fitness of shape (K configurations, n individuals) to (n,) by ``rule``."""
    raw = np.asarray(raw_per_config, dtype=np.float64)
    if raw.ndim != 2 or raw.shape[0] == 0:
        raise ValueError(f"raw fitness per configuration must have shape (K >= 1, n), got {raw.shape}")
    r = parse_rule(rule)
    if r == "mean":
        return raw.mean(axis=0)
    if r == "worst":
        return raw.max(axis=0)
    return np.quantile(raw, 1.0 - r, axis=0)


# --------------------------------------------------------------------------- specs
def _effect_class(name: str, spec: str):
    name = name.strip()
    if name not in fx.EFFECTS:
        raise UsageError(f"robust spec {spec!r}: unknown effect {name!r}; known: {', '.join(fx.EFFECTS)}")
    return fx.EFFECTS[name]


def _fields(cls) -> dict:
    return {f.name: f for f in dataclasses.fields(cls)}


def _is_int(field) -> bool:
    return field.type in (int, "int")


def _number(text: str, what: str, spec: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not math.isfinite(v):
        raise UsageError(f"robust spec {spec!r}: {what} must be a number, got {text.strip()!r}")
    return v


def _split_effects(body: str, spec: str) -> list[tuple[type, list[tuple[str, str]]]]:
    """``EFFECT:param=value,...;EFFECT:...`` -> [(class, [(param, value text), ...]), ...]."""
    out, seen = [], set()
    for part in body.replace("+", ";").split(";"):
        part = part.strip()
        if not part:
            continue
        name, _, args = part.partition(":")
        cls = _effect_class(name, spec)
        if cls.name in seen:
            raise UsageError(f"robust spec {spec!r}: effect {cls.name!r} given twice")
        seen.add(cls.name)
        fields = _fields(cls)
        params = []
        for kv in filter(None, (a.strip() for a in args.split(","))):
            key, eq, value = kv.partition("=")
            key = key.strip()
            if not eq or key not in fields or not value.strip():
                raise UsageError(f"robust spec {spec!r}: effect {cls.name!r}: bad parameter {kv!r}; "
                                 f"parameters: {', '.join(fields)}")
            params.append((key, value.strip()))
        out.append((cls, params))
    if not out:
        raise UsageError(f"robust spec {spec!r} names no effect")
    return out


def _make(cls, kwargs: dict, spec: str) -> fx.Effect:
    fields = _fields(cls)
    kw = {k: (int(round(v)) if _is_int(fields[k]) else float(v)) for k, v in kwargs.items()}
    try:
        return cls(**kw)
    except ValueError as exc:
        raise UsageError(f"robust spec {spec!r}: {exc}") from None


def _check_count(n: int, spec: str) -> None:
    if n > MAX_CONFIGURATIONS:
        raise UsageError(f"robust spec {spec!r} gives {n} configurations; at most {MAX_CONFIGURATIONS}")


def parse_grid(body: str, spec: str | None = None) -> list[Configuration]:
    """The product of ``EFFECT:param=v1|v2,...;...``; the first effect varies slowest."""
    spec = spec or f"grid:{body}"
    axes = []                      # one axis per (effect, parameter): its values
    owners = []
    for cls, params in _split_effects(body, spec):
        if not params:
            axes.append([None])
            owners.append((cls, None))
        for key, value in params:
            vals = []
            for v in value.split("|"):
                if ".." in v:
                    raise UsageError(f"robust spec {spec!r}: a grid takes values a|b|c, not a range {v.strip()!r} "
                                     "(use random:N:... to draw from ranges)")
                vals.append(_number(v, f"{cls.name} {key}", spec))
            axes.append(vals)
            owners.append((cls, key))
    n = math.prod(len(a) for a in axes)
    _check_count(n, spec)
    order = list(dict.fromkeys(cls for cls, _ in owners))
    out = []
    for combo in itertools.product(*axes):
        kwargs = {cls: {} for cls in order}
        for (cls, key), v in zip(owners, combo):
            if key is not None:
                kwargs[cls][key] = v
        out.append(tuple(_make(cls, kwargs[cls], spec) for cls in order))
    return out


def _alternatives(value: str, what: str, spec: str) -> list[tuple[float, float]]:
    alts = []
    for v in value.split("|"):
        lo, dots, hi = v.partition("..")
        a = _number(lo, what, spec)
        b = _number(hi, what, spec) if dots else a
        if b < a:
            raise UsageError(f"robust spec {spec!r}: {what} range {v.strip()!r} runs backwards")
        alts.append((a, b))
    return alts


def _draw(rng: np.random.Generator, alts: list[tuple[float, float]], integer: bool) -> float:
    lo, hi = alts[int(rng.integers(len(alts)))] if len(alts) > 1 else alts[0]
    if integer:
        return float(rng.integers(int(math.ceil(lo)), int(math.floor(hi)) + 1))
    return float(rng.uniform(lo, hi)) if hi > lo else float(lo)


def parse_random(n: int, body: str, seed: int, spec: str | None = None) -> list[Configuration]:
    """``n`` configurations drawn uniformly from the ranges of ``body``, keyed by ``seed`` only."""
    spec = spec or f"random:{n}:{body}"
    if n < 1:
        raise UsageError(f"robust spec {spec!r}: the number of draws must be at least 1")
    _check_count(n, spec)
    plan = []
    for cls, params in _split_effects(body, spec):
        fields = _fields(cls)
        plan.append((cls, [(k, _alternatives(v, f"{cls.name} {k}", spec), _is_int(fields[k])) for k, v in params]))
        for k, alts, integer in plan[-1][1]:          # fail now, not at draw k
            if integer and all(math.floor(b) < math.ceil(a) for a, b in alts):
                raise UsageError(f"robust spec {spec!r}: {cls.name} {k} is an integer; its range holds none")
            for a, b in alts:
                _make(cls, {k: a}, spec), _make(cls, {k: b}, spec)
    rng = np.random.default_rng([int(seed), 0x0B05, n])
    return [tuple(_make(cls, {k: _draw(rng, alts, integer) for k, alts, integer in params}, spec)
                  for cls, params in plan) for _ in range(n)]


def _diagnosis_doc(path: Path, spec: str) -> dict:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UsageError(f"robust spec {spec!r}: no such diagnosis file {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UsageError(f"robust spec {spec!r}: cannot read {path} as JSON: {exc}") from None
    if isinstance(doc, dict) and isinstance(doc.get("diagnosis"), dict) and "effects" not in doc:
        doc = doc["diagnosis"]                       # a wrapper holding the document
    if not isinstance(doc, dict) or not isinstance(doc.get("effects", []), list):
        raise UsageError(f"robust spec {spec!r}: {path} is not a 'gprobot diagnose --json' document "
                         "(no list of effects)")
    return doc


def diagnosis_learned(doc: dict, base: Path | str | None = None, spec: str = "diagnosis") -> tuple:
    """The learned model a diagnosis document used: its base's library effects and the learned effect
    (last), or ``()`` when it used none.

    A diagnosis uses one when ``model_used`` is ``"learned"`` (the library left a part unexplained and
    the fit was adopted; ``docs/learned.md``); its file is ``learned.file``, a relative path read
    against ``base`` (the diagnosis file's folder); ``learned.base`` (a spec, absent: ``none``) is the
    library physics the residual was fitted on top of, which may hold a partial library fit that is not
    among the diagnosis' named ``effects``.  Built by the ``--effects`` parser
    (:func:`gprobot.sim.effects.parse_spec`); a diagnosis that kept no file, or a missing or bad file,
    is a one-line UsageError."""
    if doc.get("model_used") != "learned":
        return ()
    lrn = doc.get("learned") if isinstance(doc.get("learned"), dict) else {}
    file = lrn.get("file")
    if not isinstance(file, str) or not file:
        raise UsageError(f"robust spec {spec!r}: the diagnosis used a learned effect but names no file "
                         "(diagnose with --learned-out FILE or --report DIR to keep it)")
    path = Path(file).expanduser()
    if not path.is_absolute() and base is not None:
        path = Path(base) / path
    if not path.is_file():
        raise UsageError(f"robust spec {spec!r}: the diagnosis' learned file {path} does not exist")
    on = lrn.get("base") if isinstance(lrn.get("base"), str) else "none"
    return fx.parse_spec(on) + fx.parse_spec(f"{fx.Learned.name}:file={path}")


def diagnosis_draws(doc: dict, n: int, seed: int, spec: str = "diagnosis",
                    base: Path | str | None = None) -> list[Configuration]:
    """``n`` configurations drawn from a diagnosis document (see the module docstring).

    Read defensively: an effect entry needs ``name`` and ``values`` (a dict of
    parameter -> number); ``uncertainty`` (1-sigma per parameter) may be missing
    (taken as 0); parameters the simulator's effect has no slot for are left
    out (the effect keeps its default there).  An effect the simulator does not
    know is refused with a one-line error.  A diagnosis with no effects
    (verdict ``none``) gives the nominal simulator.

    The learned model a diagnosis used (:func:`diagnosis_learned`; ``base``: the folder its
    relative file is read against) is added to every draw, unchanged: the learned effect, and the
    effects of its base that the draw does not already hold (a partial library fit the residual was
    fitted on top of; not an effect the diagnosis named or could not rule out, which are drawn).
    The learned effect has no magnitude to draw; it draws its readings from the simulator's
    random stream, which every configuration shares.  It takes nothing from the draws' random numbers, so the library part of the draws is
    the same with it or without it (a diagnosis with no learned effect gives exactly the draws it
    gave before).  Draws that come out identical (no fitted magnitude with an uncertainty) are
    evaluated once (:class:`RobustFitness`).
    """
    from .gap.recorder import BLIND_MAGNITUDES
    if n < 1:
        raise UsageError(f"robust spec {spec!r}: the number of draws must be at least 1")
    _check_count(n, spec)
    fitted = []
    for i, e in enumerate(doc.get("effects") or []):
        if not isinstance(e, dict) or not isinstance(e.get("name"), str) or not isinstance(e.get("values"), dict):
            raise UsageError(f"robust spec {spec!r}: diagnosis effect {i} has no name and values")
        cls = _effect_class(e["name"], spec)
        fields = _fields(cls)
        sig = e.get("uncertainty") if isinstance(e.get("uncertainty"), dict) else {}
        params = []
        for k, v in e["values"].items():
            if k not in fields:        # a value this simulator's effect has no slot for (e.g. a finer model's)
                continue
            s = sig.get(k, 0.0)
            s = float(s) if isinstance(s, (int, float)) and math.isfinite(s) and s > 0 else 0.0
            params.append((k, _number(str(v), f"{cls.name} {k}", spec), s))
        fitted.append((cls, params))
    names = {cls.name for cls, _ in fitted}
    tied = [t for t in (doc.get("ambiguous_with") or []) if isinstance(t, str) and t in fx.EFFECTS
            and t not in names and t in BLIND_MAGNITUDES]
    tied = list(dict.fromkeys(tied))
    extra = tuple(e for e in diagnosis_learned(doc, base, spec) if e.name not in names and e.name not in tied)
    rng = np.random.default_rng([int(seed), 0xD1A6, n])
    out = []
    for _ in range(n):
        conf = []
        for cls, params in fitted:
            lo_hi = cls.ranges
            kw = {}
            for k, v, s in params:
                x = v + s * float(rng.standard_normal()) if s > 0 else v
                if k in lo_hi:
                    x = min(max(x, lo_hi[k][0]), lo_hi[k][1])
                kw[k] = x
            conf.append(_make(cls, kw, spec))
        for t in tied:
            on = rng.uniform() < AMBIGUOUS_SHARE
            cls = fx.EFFECTS[t]
            kw = {f.name: _draw(rng, BLIND_MAGNITUDES[t][f.name], _is_int(f)) for f in dataclasses.fields(cls)
                  if f.name not in cls.form_params}      # the effect's form: the library's
            if on:
                conf.append(_make(cls, kw, spec))
        out.append(tuple(conf) + extra)
    return out


@dataclass(frozen=True)
class ConfigurationSet:
    """The resolved configurations of a robust SPEC (fixed for a run)."""

    spec: str
    configurations: tuple          # tuple[Configuration, ...]
    kinds: tuple                   # per configuration: "grid", "random" or "diagnosis"

    def __len__(self) -> int:
        return len(self.configurations)

    def specs(self) -> list[str]:
        """Each configuration as an ``--effects`` spec (``none`` for the nominal simulator)."""
        return [fx.format_spec(c) for c in self.configurations]


def parse(spec: str, seed: int = 0) -> ConfigurationSet:
    """Resolve a robust SPEC to its configurations; ``seed`` keys random and diagnosis draws."""
    if not isinstance(spec, str) or not spec.strip():
        raise UsageError("empty robust spec; give grid:..., random:N:... or DIAGNOSIS.json[:N]")
    confs, kinds = [], []
    for j, part in enumerate(p.strip() for p in spec.split("&")):
        if not part:
            raise UsageError(f"robust spec {spec!r}: empty part around '&'")
        head, _, rest = part.partition(":")
        head = head.strip().lower()
        if head == "grid":
            got, kind = parse_grid(rest, part), "grid"
        elif head == "random":
            count, _, body = rest.partition(":")
            try:
                n = int(count)
            except ValueError:
                raise UsageError(f"robust spec {part!r}: random:N:... needs the number of draws N, "
                                 f"got {count!r}") from None
            got, kind = parse_random(n, body, seed + j, part), "random"
        else:
            path, n = part, DEFAULT_DIAGNOSIS_DRAWS
            m = re.fullmatch(r"(.+?):(-?\d+)", part)
            if m:
                path, n = m.group(1), int(m.group(2))
            if not path.lower().endswith(".json"):
                raise UsageError(f"bad robust spec {part!r}; use grid:EFFECT:param=a|b;..., "
                                 "random:N:EFFECT:param=lo..hi;... or DIAGNOSIS.json[:N]")
            got = diagnosis_draws(_diagnosis_doc(Path(path), part), n, seed + j, part, base=Path(path).parent)
            kind = "diagnosis"
        confs.extend(got)
        kinds.extend([kind] * len(got))
    _check_count(len(confs), spec)
    return ConfigurationSet(spec, tuple(confs), tuple(kinds))


def to_json(cs: ConfigurationSet) -> list:
    """JSON-able configurations with full-precision magnitudes (stored in a run's settings); a learned
    effect is ``{"effect": "learned", "file": ABSOLUTE PATH}``."""
    return [[{"effect": e.name, **e.magnitudes()} for e in c] for c in cs.configurations]


def _effect_from_json(d: dict) -> fx.Effect:
    """One stored effect: a library effect from its magnitudes; one outside the library (the learned
    effect) through the ``--effects`` spec parser, which is where its file is read and checked."""
    kw = {k: v for k, v in d.items() if k != "effect"}
    if d["effect"] in fx.EFFECTS:
        return fx.EFFECTS[d["effect"]](**kw)
    return fx.parse_spec(f"{d['effect']}:" + ",".join(f"{k}={v}" for k, v in kw.items()))[0]


def from_json(spec: str, doc: list, kinds: Sequence[str] | None = None) -> ConfigurationSet:
    """The inverse of :func:`to_json` (a resumed run rebuilds its set without re-drawing)."""
    try:
        confs = tuple(tuple(_effect_from_json(d) for d in c) for c in doc)
    except (KeyError, TypeError, ValueError) as exc:
        raise UsageError(f"stored robust configurations are unreadable: {exc}") from None
    return ConfigurationSet(spec, confs, tuple(kinds) if kinds is not None else ("stored",) * len(confs))


def merged(base: Sequence[fx.Effect], conf: Sequence[fx.Effect]) -> tuple:
    """``base`` effects (``--effects``) with those of the configuration on top (same name: the configuration's)."""
    names = {e.name for e in conf}
    return tuple(e for e in base if e.name not in names) + tuple(conf)


# --------------------------------------------------------------------------- fitness
class RobustFitness:
    """The GP engine's batch-fitness seam over a configuration set.

    ``raw`` = the rule applied to the per-configuration raw fitnesses (each the
    mean over the fitness cases, as :class:`Simulator`'s).  Extras:
    ``survival_s`` (mean over configurations and cases), ``worst_survival_s``
    (the lowest per-configuration mean), ``unbalanced_turning`` (mean),
    ``success`` (the spec's success - the full time limit in every case - in
    EVERY configuration) and ``success_share`` (the fraction of configurations
    in which it succeeds).
    """

    def __init__(self, configurations: ConfigurationSet, rule: str = DEFAULT_RULE, world="corridor", cases=3,
                 robot=None, sonar=None, base_effects: Sequence[fx.Effect] | str = (), fitness: str = "sqrt",
                 seed: int = 0, threads: int | None = None, memo: bool = True,
                 memo_mb_total: float = MEMO_MB_TOTAL, poses: str | None = None):
        from .config import RobotConfig, RobustConfig, SonarConfig
        from .sim.simulator import Simulator
        from .sim.world import load_world
        if len(configurations) == 0:
            raise UsageError("a robust evaluation needs at least one configuration")
        parse_rule(rule)
        self.rule = rule
        self.configurations = configurations
        self.poses = RobustConfig(poses=RobustConfig.poses if poses is None else poses).poses
        base = fx.parse_spec(base_effects) if isinstance(base_effects, str) else tuple(base_effects)
        world = load_world(world) if isinstance(world, str) else world
        per_conf = [cases] * len(configurations)
        if self.poses == "per-configuration":
            per_conf = configuration_poses(world, cases, len(configurations), seed)
        elif self.poses == "all":
            per_conf = [all_poses(world, cases, len(configurations), seed)] * len(configurations)
            _check_simulations(len(configurations), len(per_conf[0]))
        # one Simulator per distinct (effects, start poses): configurations that came out identical (draws
        # from a diagnosis with nothing to draw, e.g. only a learned effect) share it and are evaluated once;
        # every configuration has the same noise seed, so that is exactly what K copies would give
        # (the memo budget is shared among the simulators actually built)
        keys = [(merged(base, c), cs if isinstance(cs, (int, np.integer)) else np.asarray(cs).tobytes())
                for c, cs in zip(configurations.configurations, per_conf)]
        mb = max(memo_mb_total / len(set(keys)), MEMO_MB_MIN)
        made = {}
        self.simulators = []
        for key, cs in zip(keys, per_conf):
            if key not in made:
                made[key] = Simulator(world, cases=cs, robot=robot or RobotConfig(), sonar=sonar or SonarConfig(),
                                      effects=key[0], fitness=fitness, seed=seed, threads=threads, memo=memo,
                                      memo_mb=mb)
            self.simulators.append(made[key])

    @property
    def starts(self) -> np.ndarray:
        return self.simulators[0].starts

    def per_configuration(self, population, generation: int = 0) -> list[FitnessResult]:
        """Each configuration's own FitnessResult (the simulator's seam, with its cache and memo); a
        simulator that several identical configurations share is run once."""
        done = {}
        for sim in self.simulators:
            if id(sim) not in done:
                done[id(sim)] = sim(population, generation)
        return [done[id(sim)] for sim in self.simulators]

    def __call__(self, population, generation: int = 0) -> FitnessResult:
        per = self.per_configuration(population, generation)
        raw = np.stack([r.raw for r in per])
        surv = np.stack([r.extras["survival_s"] for r in per])
        succ = np.stack([r.extras["success"] for r in per])
        return FitnessResult(raw=aggregate(raw, self.rule), extras={
            "survival_s": surv.mean(axis=0),
            "worst_survival_s": surv.min(axis=0),
            "unbalanced_turning": np.stack([r.extras["unbalanced_turning"] for r in per]).mean(axis=0),
            "success": succ.all(axis=0),
            "success_share": succ.mean(axis=0),
        })


#: key mixed with the run's seed for the per-configuration training start poses
TRAINING_POSE_KEY = 0x7C0F


def configuration_poses(world, cases: int, k: int, seed: int) -> list:
    """The fitness-case start poses of ``k`` configurations under ``poses="per-configuration"``.

    (``poses="all"`` runs every configuration on their union, :func:`all_poses`.)
    Configuration 0 runs the environment's first ``cases`` start poses (the plain run's cases);
    configuration i >= 1 runs ``cases`` jittered copies (the gap recorder's jitter, as the tests use)
    of the environment's start poses ``(i * cases + j) mod P``, so the set cycles through all P of
    them.  Drawn from ``seed`` alone: one seed fixes the run, and a resume rebuilds the same poses."""
    from .gap.recorder import start_poses
    if not (isinstance(cases, (int, np.integer)) and cases >= 1):
        raise ValueError("per-configuration start poses need a number of fitness cases, not explicit poses")
    cases = int(cases)
    n_env = len(world.start_poses)
    if cases > n_env:
        raise ValueError(f"environment {world.name!r} has {n_env} start poses; cannot run {cases} fitness cases")
    key = int(np.random.SeedSequence([int(seed), TRAINING_POSE_KEY]).generate_state(1)[0])
    # start_poses(world, n_env + m)[n_env + r] is a jittered copy of start pose r mod n_env
    jittered = start_poses(world, n_env + k * cases, key)[n_env:] if k > 1 else np.empty((0, 3))
    return [world.start_poses[:cases].copy()] + [jittered[i * cases:(i + 1) * cases] for i in range(1, k)]


def all_poses(world, cases: int, k: int, seed: int) -> np.ndarray:
    """The fitness-case start poses every configuration runs under ``poses="all"``, shape (n, 3).

    The union (in order) of :func:`configuration_poses` for max(k, ceil(m / cases)) configurations,
    m = ``RobustConfig.all_min_poses``: the poses ``per-configuration`` gives ``k`` configurations
    (K x C of them), extended by further configurations' poses where that is fewer than m (a
    2-configuration set still trains on 12 poses).  Same seed, same poses; a resume rebuilds them."""
    from .config import RobustConfig
    if not (isinstance(cases, (int, np.integer)) and cases >= 1):
        raise ValueError("--robust-poses all needs a number of fitness cases, not explicit poses")
    groups = max(int(k), -(-RobustConfig.all_min_poses // int(cases)))
    return np.concatenate(configuration_poses(world, cases, groups, seed))


#: most simulations of one individual under ``poses="all"`` (configurations x poses)
MAX_ALL_SIMULATIONS = 10_000


def _check_simulations(k: int, n_poses: int) -> None:
    if k * n_poses > MAX_ALL_SIMULATIONS:
        raise ValueError(f"--robust-poses all: {k} configurations x {n_poses} poses = {k * n_poses} simulations per "
                         f"individual; at most {MAX_ALL_SIMULATIONS} (use per-configuration, or fewer configurations)")


# --------------------------------------------------------------------------- champion validation
#: key mixed with the run's seed for the validation start poses (so they are not any other draw's)
VALIDATION_POSE_KEY = 0x7A1D


def validation_poses(world, n: int, seed: int) -> np.ndarray:
    """``n`` validation start poses (n, 3) drawn from the run's ``seed``: jittered copies of the
    environment's start poses (the gap recorder's jitter, as the transfer tests use), never one of them."""
    from .gap.recorder import start_poses
    from .sim.world import load_world
    world = load_world(world) if isinstance(world, str) else world
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"validation needs n >= 1 start poses, got {n!r}")
    key = int(np.random.SeedSequence([int(seed), VALIDATION_POSE_KEY]).generate_state(1)[0])
    k = len(world.start_poses)
    poses = start_poses(world, k + int(n), key)[k:]
    same = (np.abs(poses[:, None, :] - world.start_poses[None, :, :]).max(axis=2) == 0).any(axis=1)
    if same.any():
        raise ValueError(f"environment {world.name!r}: no room to jitter start pose(s) for validation")
    return poses


def validation_fitness(settings: dict, world, cfg, seed: int, threads: int | None = None, memo: bool = True,
                       robot=None, sonar=None):
    """The fitness of a run's settings on ``cfg.validation_cases`` validation start poses: the same
    simulator (effects, preset, seed) or the same robust configuration set and rule; None when off."""
    from .config import RobotConfig, SonarConfig
    from .sim.simulator import Simulator
    from .sim.world import load_world
    if not cfg.validation_cases:
        return None
    world = load_world(world) if isinstance(world, str) else world
    poses = validation_poses(world, cfg.validation_cases, seed)
    try:
        if settings.get("robust"):
            cs = from_json(settings["robust"], settings["robust_configurations"], settings.get("robust_kinds"))
            return RobustFitness(cs, settings.get("robust_rule", DEFAULT_RULE), world, cases=poses, robot=robot,
                                 sonar=sonar, base_effects=settings.get("effects", "none"), fitness=cfg.fitness,
                                 seed=seed, threads=threads, memo=memo)
        return Simulator(world, cases=poses, robot=robot or RobotConfig(), sonar=sonar or SonarConfig(),
                         effects=settings.get("effects", "none"), fitness=cfg.fitness, seed=seed, threads=threads,
                         memo=memo)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


# --------------------------------------------------------------------------- the evolve command's seam
def cli_settings(spec: str | None, rule: str | None, seed: int, poses: str | None = None) -> dict:
    """The run-settings entries of ``--robust SPEC --robust-rule RULE --robust-poses MODE`` ({} without ``--robust``).

    The resolved configurations are stored (full precision), so a resumed run
    rebuilds exactly this set without re-reading a diagnosis file or re-drawing.
    ``robust_poses`` is stored only when it is not the default (``shared``), so the
    settings of a run without it are those of a run from before the option.
    """
    from .config import ROBUST_POSES, RobustConfig
    if spec is None:
        if rule is not None:
            raise UsageError("--robust-rule goes with --robust SPEC")
        if poses is not None:
            raise UsageError("--robust-poses goes with --robust SPEC")
        return {}
    rule = rule if rule is not None else DEFAULT_RULE
    parse_rule(rule)
    if poses is not None and poses not in ROBUST_POSES:
        raise UsageError(f"--robust-poses takes one of {', '.join(ROBUST_POSES)}, got {poses!r}")
    cs = parse(spec, seed)
    out = {"robust": spec, "robust_rule": rule, "robust_configurations": to_json(cs),
           "robust_kinds": list(cs.kinds)}
    if poses is not None and poses != RobustConfig.poses:
        out["robust_poses"] = poses
    return out


def fitness_from_settings(settings: dict, world, cfg, seed: int, threads: int | None,
                          memo: bool = True) -> RobustFitness:
    """The robust fitness of a run's stored settings (new or resumed); ``memo=False``: ``--no-memo``."""
    cs = from_json(settings["robust"], settings["robust_configurations"], settings.get("robust_kinds"))
    try:
        return RobustFitness(cs, settings.get("robust_rule", DEFAULT_RULE), world, cases=cfg.fitness_cases,
                             base_effects=settings.get("effects", "none"), fitness=cfg.fitness, seed=seed,
                             threads=threads, memo=memo, poses=settings.get("robust_poses"))
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def summary_line(settings: dict) -> str | None:
    """One line for the evolve summary, or None for a plain run."""
    if not settings.get("robust"):
        return None
    k = len(settings.get("robust_configurations", ()))
    poses = {"per-configuration": "; start poses per configuration",
             "all": "; every configuration on all the start poses"}.get(settings.get("robust_poses"), "")
    return (f"robust    {k} configurations ({settings['robust']}), rule {settings.get('robust_rule', DEFAULT_RULE)}{poses}; "
            "the case lines below are in the simulator without them")
