"""The paper's defaults, in one documented place.

Every number that the simulator, the robot bridge, the GP engine and the gap
diagnosis must agree on lives here, with its source.  "paper" is Ebner & Zell,
*Evolving a behavior-based control architecture - from simulations to the real
world*; "conventions" is ``docs/conventions.md``; "Koza" is Koza 1992
(*Genetic Programming*), where the paper is silent; "choice" is ours.

Configuration is frozen dataclasses: override with ``dataclasses.replace``.
Unknown keys given to :func:`from_dict` are an error, not silently ignored.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

DEG = math.pi / 180.0


def sonar_bearings_rad() -> np.ndarray:
    """Bearings of the 24 sonars, 0-based index i = k - 1 (conventions: 172.5 deg - 15 deg * i)."""
    return np.array([(172.5 - 15.0 * i) * DEG for i in range(24)], dtype=np.float64)


@dataclass(frozen=True)
class RobotConfig:
    """The RWI B21 as the paper and the conventions describe it (SI units)."""

    radius_m: float = 0.267            # paper Fig. 1
    speed_mps: float = 0.1             # paper 3.1: constant forward speed
    turn_rate_rps: float = 40.0 * DEG  # paper 3.1: rotation in {+40, 0, -40} deg/s
    control_period_s: float = 0.1      # choice: 10 Hz, as the public B21 drivers
    time_limit_s: float = 300.0        # paper 3.3: 5 minutes per fitness case
    abort_range_m: float = 0.40        # paper 3.3: any sonar < 40 cm aborts the case
    sonar_origin: str = "centre"       # conventions: readings measured from the robot's centre
    sonar_max_m: float = 5.0           # choice: from the transducer (30 ms echo window)

    def __post_init__(self) -> None:
        for name in ("radius_m", "speed_mps", "turn_rate_rps", "control_period_s",
                     "time_limit_s", "abort_range_m", "sonar_max_m"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"RobotConfig.{name} must be a positive number, got {value!r}")
        if self.sonar_origin not in ("centre", "transducer"):
            raise ValueError(f"RobotConfig.sonar_origin must be 'centre' or 'transducer', "
                             f"got {self.sonar_origin!r}")

    @property
    def sonar_offset_m(self) -> float:
        """What is added to a transducer range to get a reading in this origin."""
        return self.radius_m if self.sonar_origin == "centre" else 0.0

    @property
    def sonar_limit_m(self) -> float:
        """The reading that means 'no echo' (5.267 m from the centre by default)."""
        return self.sonar_max_m + self.sonar_offset_m

    @property
    def steps_per_case(self) -> int:
        return int(round(self.time_limit_s / self.control_period_s))


@dataclass(frozen=True)
class SonarConfig:
    """The nominal sonar beam: nearest hit of a fan of rays over the cone (conventions)."""

    half_angle_rad: float = 15.0 * DEG  # Polaroid 6500 main lobe, +-15 deg
    rays: int = 5                       # rays per sonar over the cone; 1 = axis only

    def __post_init__(self) -> None:
        if not (isinstance(self.rays, int) and self.rays >= 1):
            raise ValueError(f"SonarConfig.rays must be an integer >= 1, got {self.rays!r}")
        if not (0.0 <= self.half_angle_rad < math.pi / 2):
            raise ValueError(f"SonarConfig.half_angle_rad must be in [0, pi/2), got {self.half_angle_rad!r}")

    def ray_offsets_rad(self) -> np.ndarray:
        if self.rays == 1:
            return np.zeros(1)
        return np.linspace(-self.half_angle_rad, self.half_angle_rad, self.rays)


FITNESS_FUNCTIONS = ("sqrt", "cubed")   # raw fitness per case (gprobot/fitness.py); sqrt is the default
#: most validation fitness cases a run may ask for (``GPConfig.validation_cases``)
MAX_VALIDATION_CASES = 1000

#: the constant terminals of the primitive set (paper 3.1)
EDGING_DISTANCE_M = 0.50                # EDG: the desired distance to a wall
MIN_SAFE_DISTANCE_M = 0.70              # MSD: the minimum safe distance

#: the environment the commands use when none is given (``envs/corridor.json``)
DEFAULT_ENV = "corridor"


@dataclass(frozen=True)
class GPConfig:
    """Koza-style GP run parameters.  Paper 4 unless marked."""

    population: int = 75                # paper 3, 4
    generations: int = 50               # paper 3, 4
    tournament_size: int = 7            # paper 4
    p_crossover: float = 0.85           # paper 4
    p_reproduction: float = 0.10        # paper 4
    p_mutation: float = 0.05            # paper 4
    init_min_depth: int = 2             # paper 4.4: ramped half-and-half, depths 2..6
    init_max_depth: int = 6             # (depth counts edges, Koza's convention: see tree.py)
    max_depth: int = 17                 # Koza: no operator may produce a deeper tree
    p_internal_point: float = 0.90      # Koza: 90 % internal / 10 % leaf crossover points
    mutation_max_depth: int = 4         # Koza: GROW subtrees of depth <= 4 for mutation (choice)
    duplicate_retries: int = 100        # lil-gp / ECJ: retries before a duplicate is accepted
    elitism: int = 0                    # paper had none; >0 copies the best unchanged
    fitness: str = "sqrt"               # paper 4.2: 1 - D(1 - sqrt(R_s)) for most runs
    fitness_cases: int = 3              # paper 4.2: three fitness cases in simulation
    validation_cases: int = 0           # champion validation (docs/gp.md): N fresh start poses; 0 = off
    validation_candidates: int = 10     # ... re-evaluating the last generation's top K plus the best so far

    def __post_init__(self) -> None:
        ints = ("population", "generations", "tournament_size", "init_min_depth",
                "init_max_depth", "max_depth", "mutation_max_depth", "fitness_cases")
        for name in ints:
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise ValueError(f"GPConfig.{name} must be an integer >= 1, got {value!r}")
        if self.init_min_depth > self.init_max_depth:
            raise ValueError(f"GPConfig.init_min_depth ({self.init_min_depth}) exceeds "
                             f"init_max_depth ({self.init_max_depth})")
        if self.init_max_depth > self.max_depth:
            raise ValueError(f"GPConfig.init_max_depth ({self.init_max_depth}) exceeds "
                             f"max_depth ({self.max_depth})")
        probs = (self.p_crossover, self.p_reproduction, self.p_mutation)
        if any(p < 0 for p in probs) or not math.isclose(sum(probs), 1.0, abs_tol=1e-9):
            raise ValueError(f"GPConfig operator probabilities must be >= 0 and sum to 1, got {probs}")
        if not 0.0 <= self.p_internal_point <= 1.0:
            raise ValueError(f"GPConfig.p_internal_point must be in [0, 1], got {self.p_internal_point!r}")
        if not (isinstance(self.elitism, int) and 0 <= self.elitism < self.population):
            raise ValueError(f"GPConfig.elitism must be an integer in [0, population), got {self.elitism!r}")
        if self.tournament_size > self.population:
            raise ValueError(f"GPConfig.tournament_size ({self.tournament_size}) exceeds "
                             f"population ({self.population})")
        if self.fitness not in FITNESS_FUNCTIONS:
            raise ValueError(f"GPConfig.fitness must be one of {FITNESS_FUNCTIONS}, got {self.fitness!r}")
        if not (isinstance(self.validation_cases, int) and not isinstance(self.validation_cases, bool)
                and 0 <= self.validation_cases <= MAX_VALIDATION_CASES):
            raise ValueError(f"GPConfig.validation_cases must be an integer in [0, {MAX_VALIDATION_CASES}], "
                             f"got {self.validation_cases!r}")
        if not (isinstance(self.validation_candidates, int) and not isinstance(self.validation_candidates, bool)
                and self.validation_candidates >= 1):
            raise ValueError(f"GPConfig.validation_candidates must be an integer >= 1, got {self.validation_candidates!r}")
        if not (isinstance(self.duplicate_retries, int) and self.duplicate_retries >= 0):
            raise ValueError(f"GPConfig.duplicate_retries must be an integer >= 0, got {self.duplicate_retries!r}")


#: how a robust run's configurations get their fitness-case start poses (``RobustConfig.poses``)
ROBUST_POSES = ("shared", "per-configuration", "all")


@dataclass(frozen=True)
class RobustConfig:
    """Robust evaluation across simulator configurations (``gprobot evolve --robust``, docs/robust.md)."""

    #: ``shared``: every configuration runs the same fitness cases (the environment's first start
    #: poses); ``per-configuration``: configuration 0 runs those, each further configuration its own
    #: jittered start poses drawn from the run's seed, cycling through all the environment's start
    #: positions (K configurations x C cases see K x C poses at the cost of K x C); ``all``: every
    #: configuration runs the union of those poses (at least ``all_min_poses`` of them, below), at the
    #: cost of K x K x C
    poses: str = "shared"
    #: under ``poses="all"``: the union is taken over max(K, ceil(all_min_poses / C)) configurations'
    #: per-configuration poses, so a small set still trains on this many poses.  12 because the pose
    #: control (the nominal simulator on 4 x 3 per-configuration poses, docs/robust.md) passed the test
    #: poses in every run, while the 2-configuration diagnosis set on 2 x 3 poses passed in 67 %
    all_min_poses: int = 12

    def __post_init__(self) -> None:
        if self.poses not in ROBUST_POSES:
            raise ValueError(f"RobustConfig.poses must be one of {ROBUST_POSES}, got {self.poses!r}")
        if not (isinstance(self.all_min_poses, int) and self.all_min_poses >= 1):
            raise ValueError(f"RobustConfig.all_min_poses must be an integer >= 1, got {self.all_min_poses!r}")


@dataclass(frozen=True)
class SimPreset:
    """A named simulator setting (``--sim NAME``): the robot, the sonar beam and the environment.

    The paper does not give its simulator's rays per sonar, beam width, sonar origin or exact
    geometry; a preset fixes one reading of them (``docs/calibration.md``).  ``env`` is the
    environment used where the command is given no ``--env``.
    """

    name: str
    description: str
    robot: RobotConfig = RobotConfig()
    sonar: SonarConfig = SonarConfig()
    env: str = DEFAULT_ENV


#: the named simulator settings, ``--sim NAME`` (``default``: the values above)
SIM_PRESETS: dict[str, SimPreset] = {
    "default": SimPreset("default", "the conventions: 5 rays over +-15 deg per sonar, readings from the "
                                    "robot's centre, envs/corridor.json"),
    # the calibration's pick (docs/calibration.md): the configuration nearest the paper's counts
    "paper": SimPreset("paper", "calibrated on the paper's counts: one ray per sonar (its axis), readings from the "
                                "robot's centre, a 2 s control period, start poses along the side walls "
                                "(envs/corridor_walls.json)",
                       robot=RobotConfig(control_period_s=2.0), sonar=SonarConfig(rays=1), env="corridor_walls"),
}

#: the preset the commands use when none is given
DEFAULT_SIM = "default"


def sim_preset(name: str) -> SimPreset:
    """The preset called ``name``; ValueError naming the known ones otherwise."""
    try:
        return SIM_PRESETS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown simulator preset {name!r} (known: {', '.join(SIM_PRESETS)})") from None


def to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(cls: type, data: Mapping[str, Any]):
    """Build a config from a mapping; unknown keys are an error that names them."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} setting(s): {', '.join(unknown)}")
    return cls(**dict(data))
