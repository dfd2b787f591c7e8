"""The effect library: specs, the parameter vector, and that each effect changes its stage only."""
import dataclasses

import numpy as np
import pytest

from gprobot.errors import UsageError
from gprobot.sim import effects
from gprobot.sim import kernel, pieces
from gprobot.sim.simulator import Simulator

PROG = "(IFLTE FR FL TL TR)"


def test_nominal_is_the_library_with_every_effect_off():
    assert np.array_equal(effects.pack(()), effects.NOMINAL)
    assert effects.parse_spec("none") == () and effects.parse_spec("") == ()


def test_spec_round_trip_and_composition():
    e = effects.parse_spec("specular:critical_deg=20,multipath=1;latency:latency_s=0.3")
    assert e == (effects.SpecularReflection(20.0, 1), effects.CommandLatency(0.3))
    assert effects.parse_spec(effects.format_spec(e)) == e
    p = effects.pack(e)
    assert p[effects.SPECULAR_ANGLE] == pytest.approx(np.radians(20)) and p[effects.LATENCY] == 0.3


@pytest.mark.parametrize("bad", ["warp:x=1", "latency:delay=1", "latency:latency_s=abc", "latency:latency_s=9"])
def test_bad_specs_are_usage_errors(bad):
    with pytest.raises(UsageError):
        effects.parse_spec(bad)


@pytest.mark.parametrize("name", sorted(effects.EFFECTS))
def test_every_effect_has_a_part_and_a_range_that_is_enforced(name):
    cls = effects.EFFECTS[name]
    assert cls.part in effects.PARTS == ("sensing", "motion", "odometry")
    fields = [f.name for f in dataclasses.fields(cls)]
    assert fields and set(cls.ranges) == set(fields)          # every parameter has a range, no stray one
    for key, (lo, hi, _unit) in cls.ranges.items():
        assert lo < hi, key
        for value in (lo, hi):                                # both ends are accepted and round-trip
            e = effects.parse_spec(f"{name}:{key}={value}")
            assert effects.parse_spec(effects.format_spec(e)) == e and getattr(e[0], key) == value
        for value in (lo - 1, hi + 1):                        # outside the range is bad input
            with pytest.raises(UsageError, match="outside its range"):
                effects.parse_spec(f"{name}:{key}={value}")
    # the default instance is on: it moves the parameter vector away from the nominal simulator
    assert not np.array_equal(effects.pack((cls(),)), effects.NOMINAL)


OMIT = object()


def _declared(**over):
    """The body of a complete effect class, with some attributes replaced or (OMIT) left out."""
    body = {"name": "probe", "part": "sensing", "in_library": True, "ranges": {"x": (0.0, 1.0, "")},
            "slots": {"x": 99}, "stochastic": False, "memory": (), "odometry_only": False,
            "commands_determine": True, "grid": {"x": (0.0, 0.5, 1.0)}, "blind": {"x": [(0.1, 0.9)]},
            "piece": "blind_ray"}
    body.update(over)
    ns = {k: v for k, v in body.items() if v is not OMIT}
    ns["__annotations__"] = {"x": float}
    ns["x"] = 0.5
    return dataclasses.dataclass(frozen=True)(type("Probe", (effects.Effect,), ns))


def test_a_complete_effect_registers():
    cls = _declared()
    try:
        assert effects.register(cls) is cls and effects.EFFECTS["probe"] is cls
    finally:
        effects.EFFECTS.pop("probe", None)


@pytest.mark.parametrize("over, why", [
    ({"piece": "no_such_piece"}, "no compiled kernel piece"),
    ({"piece": OMIT}, "does not declare piece"),
    ({"stochastic": OMIT, "memory": OMIT}, "does not declare stochastic, memory"),
    ({"grid": OMIT}, "does not declare grid"),
    ({"grid": {"x": ()}}, "fit grid of x empty"),
    ({"grid": None}, "must name form_of"),
    ({"grid": None, "form_of": "latency"}, "must name form_of"),          # a form of another part
    ({"grid": {"x": (0.0, 2.0)}}, "fit grid of x empty or outside its range"),
    ({"slots": {"x": effects.LATENCY}}, "clashes with"),
    ({"part": "actuation"}, "is not one of sensing, motion, odometry"),
    ({"ranges": {}}, "one range and one slot each"),
    ({"memory": ("y",)}, "name a parameter it does not have"),
    ({"blind": {"x": [(0.5, 3.0)]}}, "blind magnitudes of x outside its range"),
    ({"name": "latency"}, "is empty or taken"),
    ({"commands_determine": False}, "function of the commands"),
])
def test_an_effect_missing_a_piece_is_refused_at_registration(over, why):
    with pytest.raises(TypeError, match=why):
        effects.register(_declared(**over))
    assert "probe" not in effects.EFFECTS


def test_memoryless_and_stripping_follow_the_flags():
    # what the kernel once listed by hand: noise, cross-talk, ring timing, latency,
    # acceleration limits and battery decay keep state or draw numbers; the rest do not
    with_memory = {"noise", "crosstalk", "ring", "latency", "accel", "sonar_lag", "side_lobe", "absorption"}
    for name, cls in effects.EFFECTS.items():
        fx = effects.pack((cls(),))
        assert bool(kernel.memoryless(fx)) == (name not in with_memory), name
        assert np.array_equal(effects.strip_stochastic(fx), effects.NOMINAL) == \
            (name in ("noise", "crosstalk", "side_lobe", "absorption"))
    decaying = effects.pack(effects.parse_spec("speed:scale=1,decay_per_min=0.05"))
    assert not kernel.memoryless(decaying)
    # a longer vector (an extension riding at its end) is read by slot, untouched
    fx = np.concatenate([effects.pack(effects.parse_spec("latency:latency_s=0.3")), [7.0, 8.0]])
    assert not kernel.memoryless(fx) and effects.strip_stochastic(fx)[-2:].tolist() == [7.0, 8.0]


OUTSIDE = {"crosstalk", "dead_sonar", "side_lobe", "absorption"}


def test_the_out_of_library_effects_are_left_out_of_the_library():
    assert set(effects.EFFECTS) - set(effects.LIBRARY) == OUTSIDE and len(effects.LIBRARY) == 11
    from gprobot.gap import fit, recorder
    assert not OUTSIDE & set(fit.CANDIDATES) and not OUTSIDE & set(recorder.BLIND_LIBRARY)


@pytest.mark.parametrize("spec, changes", [
    ("specular:critical_deg=20", "sonar"), ("beam:half_deg=35", "sonar"), ("noise:sigma_m=0.05", "sonar"),
    ("ring:period_s=0.8", "sonar"), ("blind:min_m=0.58", "sonar"), ("crosstalk:p=0.5", "sonar"),
    ("sonar_lag:mask=6710886", "sonar"),
    ("dead_sonar:sonar=7", "sonar"),
    ("side_lobe:angle_deg=35,p=0.5", "sonar"),
    ("absorption:p=0.9,parity=0", "sonar"),
    ("latency:latency_s=0.5", "pose"), ("turn_gain:gain=0.7", "pose"), ("speed:scale=0.7", "pose"),
    ("accel:rot_rps2=0.5", "pose"), ("odometry:distance=0.1,heading=0.1", "odometry")])
def test_each_effect_changes_what_it_models(spec, changes):
    nom = Simulator("corridor", cases=1, robot=_short()).trajectory(PROG, 0)
    alt = Simulator("corridor", cases=1, robot=_short(), effects=spec, seed=3).trajectory(PROG, 0)
    k = min(len(nom.t), len(alt.t))
    if changes == "sonar":
        assert not np.array_equal(nom.sonar[:k], alt.sonar[:k])
    elif changes == "pose":
        assert not np.allclose(nom.pose[:k], alt.pose[:k])
    else:   # odometry drift: the motion itself is untouched
        assert np.array_equal(nom.pose, alt.pose) and not np.allclose(nom.odometry, alt.odometry)


def test_zero_magnitudes_are_bit_identical_to_nominal():
    off = "latency:latency_s=0;turn_gain:gain=1;speed:scale=1;accel:rot_rps2=0;odometry:distance=0,heading=0;" \
          "noise:sigma_m=0,rel=0;blind:min_m=0.02"
    a = Simulator("corridor", cases=1, robot=_short()).trajectory(PROG, 0)
    b = Simulator("corridor", cases=1, robot=_short(), effects=off).trajectory(PROG, 0)
    assert np.array_equal(a.pose, b.pose) and np.array_equal(a.sonar, b.sonar)


def test_ring_readings_are_stale_copies():
    t = Simulator("corridor", cases=1, robot=_short(), effects="ring:period_s=1.0").trajectory(PROG, 0)
    # with a 1 s ring at 10 Hz, each sonar refreshes once in ten periods
    same = (np.diff(t.sonar, axis=0) == 0).mean()
    assert same > 0.85
    assert pieces.latency_steps(effects.pack(effects.parse_spec("latency:latency_s=0.3")), 0.1) == 3


def _short():
    from gprobot.config import RobotConfig
    return RobotConfig(time_limit_s=30.0)


def test_sonar_lag_reports_the_previous_period_for_its_sonars_only():
    from gprobot.sim.robot import SimRobot
    late = effects.BRIDGE_LATE_SONARS
    lag = effects.parse_spec(f"sonar_lag:mask={effects.sonar_mask(late)}")
    assert lag[0].sonars() == late and effects.mask_sonars(effects.sonar_mask([1, 24])) == (1, 24)
    a, b = SimRobot("corridor"), SimRobot("corridor", effects=lag)
    prev = None
    for k in range(40):
        nominal, lagged = a.sonar(), b.sonar()
        for i in range(24):
            expect = prev[i] if (i + 1 in late and prev is not None) else nominal[i]
            assert lagged[i] == expect, (k, i)
        prev = nominal
        turn = 0.7 if k % 10 < 5 else -0.7             # turning: the lag shows
        a.step(turn, 0.1)
        b.step(turn, 0.1)
    assert np.array_equal(a.pose, b.pose)              # the motion is untouched
    with pytest.raises(ValueError):
        effects.sonar_mask([0])


def test_a_dead_sonar_reads_the_maximum_and_the_others_are_untouched():
    from gprobot.sim.robot import SimRobot
    a, b = SimRobot("corridor"), SimRobot("corridor", effects="dead_sonar:sonar=7")
    for k in range(30):
        nominal, dead = a.sonar(), b.sonar()
        assert dead[6] == a.robot.sonar_limit_m and nominal[6] < a.robot.sonar_limit_m
        assert np.array_equal(np.delete(dead, 6), np.delete(nominal, 6))
        a.step(0.7, 0.1)
        b.step(0.7, 0.1)


def test_side_lobes_only_shorten_readings_at_the_given_rate():
    from gprobot.sim.robot import SimRobot
    a, b = SimRobot("corridor"), SimRobot("corridor", effects="side_lobe:angle_deg=35,p=0.5")
    d = []
    for k in range(100):
        d.append(b.sonar() - a.sonar())
        a.step(0.7, 0.1)
        b.step(0.7, 0.1)
    d = np.array(d)
    assert (d <= 1e-12).all()                         # a side-lobe echo is never later
    assert 0.1 < (d < -1e-9).mean() < 0.5             # at most p of the pings, where a wall lies there


def test_absorbing_walls_only_lose_echoes_and_only_on_their_segments():
    from gprobot.sim import pieces
    from gprobot.sim.raycast import incidence_rad
    from gprobot.sim.robot import SimRobot
    nominal, absorbed = SimRobot("corridor"), SimRobot("corridor", effects="absorption:p=0.9,parity=0")
    longer = 0
    for k in range(100):
        d = absorbed.sonar() - nominal.sonar()
        assert (d >= -1e-12).all()                     # a lost echo reads longer, never shorter
        longer += int((d > 1e-9).sum())
        nominal.step(0.7, 0.1)
        absorbed.step(0.7, 0.1)
    assert longer > 0
    world = nominal.world.arrays
    fx = effects.pack(effects.parse_spec("absorption:p=0.9,parity=1"))
    for seg in (0, 1):
        ex, ey = world.segments[seg, 2] - world.segments[seg, 0], world.segments[seg, 3] - world.segments[seg, 1]
        n = np.hypot(ex, ey)
        rates = []
        for a in np.radians([10.0, 45.0, 80.0]):       # rays at these incidences onto the wall
            nx, ny = ey / n, -ex / n
            dx, dy = -(np.cos(a) * nx) + np.sin(a) * ex / n, -(np.cos(a) * ny) + np.sin(a) * ey / n
            inc = incidence_rad(world, seg, dx, dy)
            lost = np.mean([pieces.absorption_ray(world, seg, dx, dy, fx, 3, 0, 0, key) for key in range(3000)])
            rates.append(lost)
            if seg % 2 == 1:                           # the absorbing parity: p x incidence / 90 deg
                assert abs(lost - 0.9 * inc / (np.pi / 2)) < 0.04, (seg, np.degrees(inc), lost)
        if seg % 2 == 0:
            assert rates == [0.0, 0.0, 0.0]            # the other walls never absorb
        else:
            assert rates[0] < rates[1] < rates[2]      # growing with incidence


# --- the ring's firing schedule (its form, read from the logs by the diagnosis) -------------
def _schedules():
    """Every schedule the ring can take: (groups, interleave, order_step)."""
    import math
    return [(g, i, k) for g in (1, 2, 3, 4, 6, 8, 12, 24) for i in (0, 1) for k in range(1, max(g, 2))
            if math.gcd(k, g) == 1]


def test_the_default_schedule_is_the_library_sequence_bit_for_bit():
    plain = effects.parse_spec("ring:period_s=0.5")
    explicit = effects.parse_spec("ring:period_s=0.5,groups=24,interleave=1,order_step=1")
    assert plain == explicit and effects.format_spec(explicit) == "ring:period_s=0.5"   # spec unchanged
    assert plain[0].magnitudes() == {"period_s": 0.5}
    assert np.array_equal(effects.pack(plain), effects.pack(explicit))
    assert np.array_equal(effects.pack(()), effects.NOMINAL)
    # the phases of the library's sequence: sonar i fires at i * period / 24
    fx = effects.pack(plain)
    from gprobot.sim import pieces
    for step in range(1, 60):
        t = step * 0.1
        for i in range(24):
            ph = i * 0.5 / 24
            assert pieces.ring_fires(i, 24, step, 0.1, fx) == (np.floor((t - ph) / 0.5) != np.floor((t - 0.1 - ph) / 0.5))
    assert list(plain[0].firing_slots()) == list(range(24))


def test_the_schedule_matches_the_foreign_generators_grammar():
    """Group of each sonar and firing order as the foreign generator (written apart) defines
    them: the n-th group firing is group order[n mod groups], so a group's slot is that n."""
    from gprobot.foreign import effects as foreign
    for g, i, k in [s for s in _schedules() if s[0] >= 2]:          # it has 2 groups or more
        ring = effects.RingFiring(period_s=1.0, groups=g, interleave=i, order_step=k)
        theirs = foreign.Ring(period_s=1.0, groups=g, interleave=i, order_step=k)
        slot_of_group = {int(grp): n for n, grp in enumerate(theirs.firing_order())}
        assert [slot_of_group[int(grp)] for grp in theirs.sonar_groups()] == list(ring.firing_slots()), (g, i, k)


def test_a_schedule_fires_its_groups_together_and_in_order():
    spec = "ring:period_s=0.66,groups=6,interleave=0,order_step=5"
    t = Simulator("corridor", cases=1, robot=_short(), effects=spec).trajectory(PROG, 0)
    fx = effects.pack(effects.parse_spec(spec))
    from gprobot.sim import pieces
    fires = np.array([[pieces.ring_fires(i, 24, k, 0.1, fx) for i in range(24)] for k in range(1, 200)])
    for grp in range(6):                              # contiguous blocks fire at the same steps
        block = fires[:, 4 * grp:4 * grp + 4]
        assert (block == block[:, :1]).all()
    assert (fires.sum(axis=1) <= 8).all() and fires.any(axis=0).all()
    first = [int(np.argmax(fires[:, 4 * grp])) + 1 for grp in range(6)]
    # slot m fires first at m x 0.11 s, in the step that ends after it (slot 0: a period in);
    # group 5 * m mod 6 has slot m, so groups 0..5 have slots 0, 5, 4, 3, 2, 1
    assert first == [7, 6, 5, 4, 3, 2]
    # a sonar that did not fire repeats its reading bit for bit
    rows = min(len(t.sonar) - 1, fires.shape[0])
    d = np.diff(t.sonar[:rows + 1], axis=0) != 0
    assert not (d & ~fires[:rows]).any()


# --- a ring-fired sonar reads at the pose of its firing time -----------------------------------
@pytest.mark.parametrize("spec", ["ring:period_s=0.5", "ring:period_s=0.42,groups=4,interleave=1,order_step=3",
                                  "ring:period_s=1.3,groups=12,interleave=0,order_step=5"])
def test_the_firing_age_is_the_time_since_the_sonars_own_firing(spec):
    """t - t_f for the firing t_f = slot x period / groups + n x period that falls in (t - dt, t]
    (found here by listing the firings), -1 when none does; at step 0 every sonar fires now."""
    fx = effects.pack(effects.parse_spec(spec))
    ring = effects.parse_spec(spec)[0]
    slots, g_n, period, dt = list(ring.firing_slots()), len(set(ring.firing_slots())), ring.period_s, 0.1
    for step in range(0, 80):
        t = step * dt
        for i in range(24):
            age = pieces.ring_age(i, 24, step, dt, fx)
            if step == 0:
                assert age == 0.0
                continue
            times = [slots[i] * period / g_n + n * period for n in range(int(t / period) + 2)]
            inside = [tf for tf in times if t - dt + 1e-9 < tf <= t + 1e-9]
            if inside:
                assert age == pytest.approx(t - inside[0], abs=1e-9) and 0.0 <= age < dt
            else:
                assert age == -1.0
            assert pieces.ring_fires(i, 24, step, dt, fx) == (age >= 0.0)
    off = effects.pack(())
    assert all(pieces.ring_age(i, 24, s, dt, off) == 0.0 for i in range(24) for s in range(5))


def test_without_a_ring_period_above_the_control_period_nothing_changes_bit_for_bit():
    nominal = Simulator("corridor", cases=2, robot=_short()).trajectory(PROG, 1)
    every_period = Simulator("corridor", cases=2, robot=_short(), effects="ring:period_s=0.1").trajectory(PROG, 1)
    for name in ("pose", "sonar", "cmd"):
        assert np.array_equal(getattr(nominal, name), getattr(every_period, name)), name


@pytest.mark.parametrize("spec", ["ring:period_s=0.5", "ring:period_s=0.42,groups=4,interleave=1,order_step=3"])
def test_a_ring_run_differs_only_by_the_firing_pose(spec):
    """Each reading a ring-fired sonar takes is the nominal sensor's at the pose of its firing,
    interpolated (x, y linearly, heading on the shorter arc) between the previous period's pose
    and this one's; one fired at age 0 reads bit for bit what the period's pose gives."""
    sim = Simulator("corridor", cases=2, robot=_short(), effects=spec)
    t = sim.trajectory(PROG, 1)
    assert np.ptp(t.pose[:, 2]) > 0.3                 # it turns: the heading matters
    nominal = effects.pack(())
    rays = kernel.ray_table(sim.bearings, sim.rp, nominal)
    readings, scratch = np.empty(24), kernel.sense_scratch(24)
    n_aged = n_now = 0
    for k in range(1, len(t.sonar)):
        for i in range(24):
            age = pieces.ring_age(i, 24, k, 0.1, sim.fx)
            if age < 0.0:
                assert t.sonar[k, i] == t.sonar[k - 1, i]             # not fired: held
                continue
            a, b = t.pose[k - 1], t.pose[k]
            u = 1.0 - age / 0.1                                       # share of the period done
            dth = (b[2] - a[2] + np.pi) % (2 * np.pi) - np.pi
            pose = (a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1]), a[2] + u * dth)
            if age == 0.0:
                pose, n_now = b, n_now + 1
            else:
                n_aged += 1
            kernel.sense(sim.world.arrays, *pose, rays, sim.rp, nominal, 0, 0, k, readings, scratch)
            if age == 0.0:
                assert t.sonar[k, i] == readings[i]                   # bit for bit
            else:
                assert t.sonar[k, i] == pytest.approx(readings[i], abs=1e-9), (k, i, age)
    assert n_aged > 100 and (n_now > 10 or "groups" in spec)


def test_a_moving_ring_reads_between_the_poses_and_the_stepped_robot_agrees():
    """Against reading every fired sonar at the period's pose (the rule before), the firing pose
    changes readings while turning; the single-robot simulator steps the very same rule."""
    from gprobot.sim.robot import SimRobot
    from gprobot.interpreter import Program
    spec = "ring:period_s=0.42,groups=4,interleave=1,order_step=3"
    sim = Simulator("corridor", cases=2, robot=_short(), effects=spec)
    t = sim.trajectory(PROG, 1)
    rays = kernel.ray_table(sim.bearings, sim.rp, sim.fx)
    readings, scratch = np.empty(24), kernel.sense_scratch(24)
    old = np.empty_like(t.sonar)
    for k in range(len(t.sonar)):                    # the old rule: no previous pose (standing still)
        kernel.sense(sim.world.arrays, *t.pose[k], rays, sim.rp, sim.fx, sim.seed, 1, k, readings, scratch)
        old[k] = readings
    assert np.abs(old - t.sonar).max() > 0.01
    robot = SimRobot("corridor", robot=_short(), effects=spec, case_key=1)
    robot.reset(sim.starts[1])
    prog = Program.parse(PROG)
    from gprobot.interpreter import execute
    frames, saved, turn = np.empty(len(prog.codes) + 1, dtype=np.int64), np.empty(len(prog.codes) + 1), 0.0
    for k in range(len(t.sonar)):
        s = robot.sonar()
        assert np.array_equal(s, t.sonar[k]), k
        turn, _ = execute(prog.codes, prog.spans, 0, s, turn, sim.robot.turn_rate_rps, frames, saved)
        robot.step(turn, sim.robot.speed_mps)


def test_bad_schedules_are_usage_errors():
    for bad in ("ring:groups=5", "ring:groups=12,order_step=4", "ring:interleave=2", "ring:groups=0",
                "specular:soft_deg=-1", "specular:soft_deg=20"):
        with pytest.raises(UsageError):
            effects.parse_spec(bad)


def _memo_on_and_off(spec, pop_seed):
    """A random population of 40 in 2 cases of 40 s with the memo off and on: bit for bit the same.
    Returns the population and the memo-off result."""
    from gprobot import evolve
    from gprobot.config import RobotConfig
    pop = evolve.ramped_half_and_half(evolve.make_rng(pop_seed), 40, 2, 6)
    x, y = (Simulator("corridor", 2, robot=RobotConfig(time_limit_s=40.0), effects=spec, seed=4,
                      memo=memo).evaluate_cases(pop) for memo in (False, True))
    for name in ("survival_s", "rotation_sum_rad", "reason", "raw_case"):
        assert np.array_equal(getattr(x, name), getattr(y, name)), name
    return pop, x


def test_the_memo_is_exact_with_a_schedule():
    from gprobot.config import RobotConfig
    pop, x = _memo_on_and_off("ring:period_s=0.66,groups=6,interleave=0,order_step=5;noise:sigma_m=0.01", 3)
    plain = Simulator("corridor", 2, robot=RobotConfig(time_limit_s=40.0), effects="ring:period_s=0.66;noise:sigma_m=0.01",
                      seed=4, memo=False).evaluate_cases(pop)
    assert not np.array_equal(plain.survival_s, x.survival_s) or not np.array_equal(plain.raw_case, x.raw_case)


def test_the_diagnosis_tries_every_distinct_schedule_once():
    from gprobot.gap.fit import ring_forms
    forms = ring_forms()
    assert forms[0] == {"groups": 24, "interleave": 1, "order_step": 1}      # the library's first
    patterns = [tuple(effects.RingFiring(period_s=1.0, **f).firing_slots()) + (f["groups"],) for f in forms]
    assert len(set(patterns)) == len(patterns)                                 # no two fire alike
    every = {tuple(effects.RingFiring(period_s=1.0, groups=g, interleave=i, order_step=k).firing_slots()) + (g,)
             for g, i, k in _schedules()}
    assert every == set(patterns)                                              # and none is missing


# --- the specular loss's shape (its form) ------------------------------------------------------
def test_a_hard_specular_cut_is_unchanged_and_a_soft_one_ramps():
    hard = effects.parse_spec("specular:critical_deg=25")
    assert effects.format_spec(hard) == "specular:critical_deg=25,multipath=0"      # spec as before
    assert np.array_equal(effects.pack(hard), effects.pack(effects.parse_spec("specular:critical_deg=25,soft_deg=0")))
    soft = effects.pack(effects.parse_spec("specular:critical_deg=25,soft_deg=4"))
    from gprobot.sim import pieces
    th = np.degrees([pieces.specular_threshold(soft, k) for k in range(4000)])
    # each ray's critical angle is logistic around 25 deg with scale 4: the share lost at a is
    # 1 / (1 + exp(-(a - 25) / 4))
    for a in (17.0, 25.0, 33.0):
        assert (th < a).mean() == pytest.approx(1.0 / (1.0 + np.exp(-(a - 25.0) / 4.0)), abs=0.03)
    assert np.array_equal(th, np.degrees([pieces.specular_threshold(soft, k) for k in range(4000)]))  # keyed
    t_hard = Simulator("corridor", cases=1, robot=_short(), effects="specular:critical_deg=25").trajectory(PROG, 0)
    t_soft = Simulator("corridor", cases=1, robot=_short(), effects="specular:critical_deg=25,soft_deg=4").trajectory(PROG, 0)
    k = min(len(t_hard.sonar), len(t_soft.sonar))
    assert not np.array_equal(t_hard.sonar[:k], t_soft.sonar[:k])


def test_the_memo_is_exact_with_a_soft_specular_loss():
    _memo_on_and_off("specular:critical_deg=22,soft_deg=3,multipath=1", 5)
