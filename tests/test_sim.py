"""The simulator pipeline: kinematics, guards, fitness, batching, determinism."""
import math

import numpy as np
import pytest

from gprobot import tree
from gprobot.config import DEG, RobotConfig, SonarConfig
from gprobot.sim import effects, kernel
from gprobot.fitness import adjusted, case_fitness
from gprobot.sim.robot import SimRobot
from gprobot.sim.simulator import Simulator

W = 40.0 * DEG


# --- kinematics -----------------------------------------------------------
def test_straight_ten_seconds_is_one_metre():
    pose = np.array([1.0, 2.0, 0.3])
    for _ in range(100):
        kernel.move(pose, 0.0, 0.1, 0.1)
    assert pose[0] == pytest.approx(1.0 + math.cos(0.3), abs=1e-12)
    assert pose[1] == pytest.approx(2.0 + math.sin(0.3), abs=1e-12)
    assert pose[2] == 0.3


def test_nine_seconds_at_forty_degrees_is_a_full_circle():
    pose = np.array([0.0, 0.0, 0.0])
    xs = []
    for _ in range(90):
        kernel.move(pose, W, 0.1, 0.1)
        xs.append(pose[:2].copy())
    assert pose[2] == pytest.approx(2 * math.pi, abs=1e-12)
    assert pose[:2] == pytest.approx([0.0, 0.0], abs=1e-12)
    # exact arcs: every point lies on the circle of radius v / w around (0, v / w)
    r = 0.1 / W
    d = np.hypot(np.array(xs)[:, 0], np.array(xs)[:, 1] - r)
    assert np.allclose(d, r, atol=1e-12)


def test_right_turn_goes_clockwise():
    pose = np.array([0.0, 0.0, 0.0])
    kernel.move(pose, -W, 0.1, 1.0)
    assert pose[1] < 0 and pose[2] == pytest.approx(-W)


# --- fitness (paper 3.3, 4.2) ---------------------------------------------
def test_fitness_formulas_on_hand_cases():
    # survived 150 s of 300, no net rotation: D = 0.5, R_s = 0
    assert case_fitness(150.0, 0.0, "sqrt") == pytest.approx(0.5)
    assert case_fitness(150.0, 0.0, "cubed") == pytest.approx(0.5)
    # full time, turning left a quarter of the time on balance: R_s = 0.25
    rs = 0.25 * W * 300.0
    assert case_fitness(300.0, rs, "sqrt") == pytest.approx(1 - (1 - 0.5))
    assert case_fitness(300.0, -rs, "cubed") == pytest.approx(1 - 0.75 ** 3)
    # circling forever: R_s = 1 -> raw 1 whatever the survival
    assert case_fitness(300.0, W * 300.0, "sqrt") == pytest.approx(1.0)
    # t = 0: raw 1
    assert case_fitness(0.0, 5.0, "sqrt") == 1.0
    assert adjusted(0.0) == 1.0 and adjusted(1.0) == 0.5


def test_unknown_fitness_name_is_refused():
    with pytest.raises(ValueError, match="unknown fitness"):
        case_fitness(1.0, 0.0, "square")


# --- guards and behaviour in the corridor --------------------------------
@pytest.fixture(scope="module")
def corridor():
    return Simulator("corridor", cases=3)


def test_rhalt_drives_straight_into_the_sonar_abort(corridor):
    tr = corridor.trajectory("RHALT", 0)
    assert tr.reason == "sonar_abort"
    assert np.all(tr.cmd[:, 0] == 0.0)
    # straight line at 0.1 m/s: 10 s -> 1.0 m
    p0, p100 = tr.pose[0], tr.pose[100]
    assert np.hypot(*(p100[:2] - p0[:2])) == pytest.approx(1.0, abs=1e-9)
    # every reading the controller saw was >= 0.40 m; the next one was not
    assert tr.sonar.min() >= 0.40
    sim_robot = SimRobot(corridor.world)
    sim_robot.reset(tr.pose[-1])
    assert sim_robot.sonar().min() < 0.40
    assert tr.survival_s == pytest.approx(len(tr.t) * 0.1)


def test_without_sonar_abort_the_tactile_guard_stops_the_robot(corridor):
    blind = Simulator(corridor.world, cases=1, effects=[effects.BlindZone(min_m=0.6)])
    tr = blind.trajectory("RHALT", 0)
    assert tr.reason == "bump"
    sim_robot = SimRobot(corridor.world)
    sim_robot.reset(tr.pose[-1])
    assert sim_robot.contact()


def test_motion_does_not_start_inside_the_abort_distance(corridor):
    # start where RHALT was stopped: a reading < 0.40 m at t = 0
    tr0 = corridor.trajectory("RHALT", 0)
    tr = corridor.trajectory("TL", 0, start_pose=tr0.pose[-1])
    assert tr.survival_s == 0.0 and tr.reason == "sonar_abort" and len(tr.t) == 0


def test_paper_best_individual_survives_the_corridor(corridor):
    res = corridor.evaluate_cases(tree.Population.from_sexprs(["(IFLTE FR FL TL TR)"]))
    assert res.success[0]
    assert np.all(res.survival_s == 300.0)
    # it centres by alternating turns: little unbalanced turning, so a good fitness
    assert res.raw[0] < 0.3


def test_centring_turns_away_from_the_nearer_side(corridor):
    from gprobot.interpreter import Controller
    c = Controller("(IFLTE FR FL TL TR)")
    s = np.full(24, 2.0)
    s[15] = 0.6           # sonar 16: front right is near
    assert c.step(s) == pytest.approx(W)         # turn left, away from it
    s = np.full(24, 2.0)
    s[7] = 0.6            # sonar 8: front left is near
    assert c.step(s) == pytest.approx(-W)


def test_turning_in_place_survives_but_scores_worst(corridor):
    res = corridor.evaluate_cases(tree.Population.from_sexprs(["TL", "TR"]))
    assert np.all(res.reason == kernel.REASON_TIME)
    assert np.allclose(res.raw, 1.0)     # R_s = 1


# --- batch == single, determinism ----------------------------------------
def _random_population(n, seed):
    rng = np.random.default_rng(seed)
    progs = []
    for _ in range(n):
        # small random trees built from the grammar, no dependency on evolve.py
        def grow(d):
            if d == 0 or rng.random() < 0.3:
                return [int(rng.integers(tree.FL, tree.TR + 1))]
            op = tree.IFLTE if rng.random() < 0.6 else tree.PROGN2
            out = [op]
            for _ in range(tree.ARITY[op]):
                out += grow(d - 1)
            return out
        progs.append(np.array(grow(4), dtype=np.uint8))
    return tree.Population.from_programs(progs)


def test_batch_equals_recorded_single_runs(corridor):
    # the batch skips repeated cycles, recording never does: they must agree
    pop = _random_population(24, 1)
    res = corridor.evaluate_cases(pop)
    circling = (res.survival_s == 300.0) & (res.unbalanced_turning > 0.999)
    assert circling.any() and not circling.all()     # both kinds of case are covered
    for i in range(len(pop)):
        for c in range(3):
            tr = corridor.trajectory(pop.sexpr(i), c)
            assert tr.survival_s == res.survival_s[i, c]
            assert tr.rotation_sum_rad == pytest.approx(res.rotation_sum_rad[i, c], rel=1e-9, abs=1e-9)
            assert tr.reason == kernel.REASONS[res.reason[i, c]]


def test_sim_robot_steps_like_the_kernel(corridor):
    from gprobot.interpreter import Controller
    fx = [effects.CommandLatency(latency_s=0.3), effects.RangeNoise(sigma_m=0.01, rel=0.01),
          effects.RingFiring(period_s=0.5), effects.AccelerationLimit(rot_rps2=2.0, trans_mps2=0.5)]
    sim = Simulator(corridor.world, cases=1, effects=fx, seed=5)
    tr = sim.trajectory("(IFLTE FR FL TL TR)", 0)
    robot = SimRobot(corridor.world, effects=fx, seed=5, case_key=0)
    robot.reset(corridor.world.start_poses[0])
    ctl = Controller("(IFLTE FR FL TL TR)")
    for k in range(200):
        s = robot.sonar()
        assert np.array_equal(s, tr.sonar[k])
        assert np.array_equal(robot.pose, tr.pose[k])
        robot.step(ctl.step(s), 0.1)


@pytest.mark.parametrize("fx", [(), (effects.RangeNoise(sigma_m=0.05, rel=0.02), effects.Crosstalk(p=0.2))])
def test_results_do_not_depend_on_thread_count(corridor, fx):
    pop = _random_population(30, 2)
    a = Simulator(corridor.world, 3, effects=fx, seed=9, threads=1).evaluate_cases(pop)
    b = Simulator(corridor.world, 3, effects=fx, seed=9, threads=2).evaluate_cases(pop)
    assert np.array_equal(a.raw_case, b.raw_case)
    assert np.array_equal(a.survival_s, b.survival_s)


def test_noise_changes_with_seed_and_not_otherwise(corridor):
    fx = [effects.RangeNoise(sigma_m=0.05, rel=0.0)]
    t1 = Simulator(corridor.world, 1, effects=fx, seed=1).trajectory("RHALT", 0)
    t2 = Simulator(corridor.world, 1, effects=fx, seed=1).trajectory("RHALT", 0)
    t3 = Simulator(corridor.world, 1, effects=fx, seed=2).trajectory("RHALT", 0)
    assert np.array_equal(t1.sonar, t2.sonar)
    assert not np.array_equal(t1.sonar[:50], t3.sonar[:50])


def test_nominal_readings_are_clamped_and_centre_based(corridor):
    robot = SimRobot(corridor.world)
    s = robot.sonar()
    limit = RobotConfig().sonar_limit_m
    assert s.shape == (24,) and np.all(s <= limit) and np.all(s >= RobotConfig().radius_m)
    # the transducer origin subtracts the ring radius from every echo
    rt = SimRobot(corridor.world, robot=RobotConfig(sonar_origin="transducer"))
    st = rt.sonar()
    echo = s < limit
    assert np.allclose(st[echo], s[echo] - RobotConfig().radius_m)


def test_one_ray_sonar_sees_less_than_the_fan(corridor):
    robot5 = SimRobot(corridor.world)
    robot1 = SimRobot(corridor.world, sonar=SonarConfig(rays=1))
    for pose in corridor.world.start_poses:
        robot5.reset(pose)
        robot1.reset(pose)
        assert np.all(robot5.sonar() <= robot1.sonar() + 1e-12)


def test_specular_reflection_only_lengthens_readings(corridor):
    nominal = SimRobot(corridor.world)
    spec = SimRobot(corridor.world, effects=[effects.SpecularReflection(critical_deg=20.0)])
    longer = 0
    for pose in corridor.world.start_poses:
        nominal.reset(pose)
        spec.reset(pose)
        a, b = nominal.sonar(), spec.sonar()
        assert np.all(b >= a - 1e-12)
        longer += int(np.sum(b > a + 1e-9))
    assert longer > 0


def test_turn_gain_and_speed_scale_change_motion(corridor):
    robot = SimRobot(corridor.world, effects=[effects.TurnRateGain(gain=0.5), effects.SpeedScale(scale=0.5)])
    robot.reset([1.0, 0.78, 0.0])
    for _ in range(10):
        robot.step(W, 0.1)
    assert robot.pose[2] == pytest.approx(0.5 * W * 1.0)
    assert robot.rotation_sum_rad == pytest.approx(0.5 * W)


def test_simulator_rejects_bad_settings(corridor):
    with pytest.raises(ValueError, match="start poses"):
        Simulator(corridor.world, cases=99)
    with pytest.raises(ValueError, match="seed"):
        Simulator(corridor.world, seed=-1)
    with pytest.raises(ValueError, match="fitness"):
        Simulator(corridor.world, fitness="linear")


def test_fitness_seam_caches_programs_without_changing_results(corridor):
    pop = _random_population(20, 3)
    sim = Simulator(corridor.world, 3)
    direct = sim.evaluate_cases(pop)
    first = sim(pop, 0)
    again = sim(tree.Population.from_programs(pop.programs()[::-1] + pop.programs()[:3]), 1)
    assert np.array_equal(first.raw, direct.raw)
    assert np.array_equal(again.raw, np.concatenate([direct.raw[::-1], direct.raw[:3]]))
    assert np.array_equal(first.extras["success"], direct.success)


def test_unbalanced_turning_uses_the_robots_own_turn_rate(corridor):
    slow = Simulator(corridor.world, 1, robot=RobotConfig(turn_rate_rps=20.0 * DEG))
    res = slow.evaluate_cases(tree.Population.from_sexprs(["TL"]))
    assert res.unbalanced_turning[0, 0] == pytest.approx(1.0)
