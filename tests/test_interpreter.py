"""The one interpreter: hand-written trees with chosen sonar vectors, and the
compiled interpreter against the plain reference evaluator on random trees."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gprobot import evolve
from gprobot.interpreter import EDG_M, MSD_M, Controller, Program, execute
import strategies
from reference_interpreter import GROUPS, Reference

W = 0.6981317007977318          # 40 deg/s in rad/s
FAR = 3.0


def sonar(**readings):
    """24 readings, FAR by default; ``s12=1.0`` sets sonar 12 (1-based)."""
    s = np.full(24, FAR)
    for name, value in readings.items():
        s[int(name[1:]) - 1] = value
    return s


def run(text, s, turn=0.0):
    """(turn_rps, nodes) after one evaluation of ``text`` on readings ``s``."""
    p = Program.parse(text)
    n = len(p.codes) + 1
    return execute(p.codes, p.spans, 0, np.asarray(s, dtype=np.float64), turn, W,
                   np.zeros(n, np.int64), np.zeros(n))


def test_iflte_evaluates_only_the_taken_branch():
    # EDG (0.5) <= MSD (0.7): c runs, d (TR, evaluated last were it lazy-free) must not act
    assert run("(IFLTE EDG MSD TL TR)", sonar()) == (W, 4)
    assert run("(IFLTE MSD EDG TL TR)", sonar()) == (-W, 4)
    # the untaken branch is a whole subtree with motor terminals: none of them acts
    turn, nodes = run("(IFLTE MSD EDG (PROGN2 TL (PROGN2 TR TL)) SS)", sonar(), turn=0.25)
    assert (turn, nodes) == (0.25, 4)
    turn, nodes = run("(IFLTE EDG MSD SS (PROGN2 TL (PROGN2 TR TL)))", sonar(), turn=0.25)
    assert (turn, nodes) == (0.25, 4)


def test_iflte_compares_less_or_equal():
    # FL = 0.5 = EDG: a <= b holds at equality
    assert run("(IFLTE EDG FL TL TR)", sonar(s7=0.5))[0] == W
    assert run("(IFLTE EDG FL TL TR)", sonar(s7=0.4999))[0] == -W
    assert run("(IFLTE FL EDG TL TR)", sonar(s7=0.5))[0] == W


def test_iflte_evaluates_a_and_b_before_the_branch():
    # motor terminals in a and b act (in order a, b), then the branch may override
    assert run("(IFLTE TL TR SS MSD)", sonar())[0] == -W            # b (TR) ran last
    assert run("(IFLTE TR TL SS MSD)", sonar())[0] == W
    assert run("(IFLTE TR TL RHALT MSD)", sonar())[0] == 0.0        # TR=TL value: c runs


def test_progn2_order_and_return_value():
    assert run("(PROGN2 TL TR)", sonar()) == (-W, 3)
    assert run("(PROGN2 TR TL)", sonar()) == (W, 3)
    # PROGN2 returns its second argument: EDG (0.5) <= FL (0.6) -> TL; MSD would give TR
    assert run("(IFLTE (PROGN2 MSD EDG) FL TL TR)", sonar(s7=0.6))[0] == W
    assert run("(IFLTE (PROGN2 EDG MSD) FL TL TR)", sonar(s7=0.6))[0] == -W


def test_last_motor_terminal_wins():
    assert run("(PROGN2 TL (PROGN2 RHALT TR))", sonar())[0] == -W
    assert run("(PROGN2 TR (IFLTE EDG MSD RHALT TL))", sonar())[0] == 0.0
    assert run("(PROGN2 (PROGN2 TR RHALT) TL)", sonar(), turn=-W)[0] == W


@pytest.mark.parametrize("motor, pair", [("TL", (11, 12)), ("RHALT", (12, 13)), ("TR", (13, 14))])
def test_motor_terminal_returns_mean_of_its_two_sonars(motor, pair):
    i, j = pair
    readings = {f"s{i}": 1.0, f"s{j}": 2.0}          # mean 1.5, min 1.0
    # compare the motor terminal's value with FL (sonars 7..10, set to x)
    for x in (1.5, 1.51, 1.49, 1.2, 1.0):
        s = sonar(**readings, s7=x, s8=x, s9=x, s10=x)
        expected = 1.5 <= x                          # the branch c runs iff value <= FL
        turn_c, _ = run(f"(IFLTE {motor} FL RHALT TR)", s, turn=0.3)
        turn_d, _ = run(f"(IFLTE {motor} FL TR RHALT)", s, turn=0.3)
        assert (turn_c == 0.0) == expected and (turn_d == -W) == expected, x
    # the other sonars of FM do not enter the mean
    others = [k for k in (11, 12, 13, 14) if k not in pair]
    s = sonar(**readings, **{f"s{k}": 0.01 for k in others}, s7=1.5, s8=1.5, s9=1.5, s10=1.5)
    assert run(f"(IFLTE {motor} FL RHALT TR)", s)[0] == 0.0


@pytest.mark.parametrize("terminal", sorted(GROUPS))
def test_sensor_terminal_reads_exactly_its_sonars(terminal):
    group = GROUPS[terminal]
    for k in range(1, 25):
        # one sonar near (0.5 m), the rest far: T <= MSD exactly when k is one of T's sonars
        turn, _ = run(f"(IFLTE {terminal} MSD TL TR)", sonar(**{f"s{k}": 0.5}))
        assert (turn == W) == (k in group), (terminal, k)
    # the minimum of the four, not the mean: three far, one at 0.69
    k = group[-1]
    assert run(f"(IFLTE {terminal} MSD TL TR)", sonar(**{f"s{k}": 0.69}))[0] == W
    assert len(group) == (24 if terminal == "SS" else 4)


def test_ss_is_min_of_all_24():
    s = np.linspace(1.0, 3.3, 24)
    s[17] = 0.6123
    prog = "(IFLTE SS FL TL TR)"
    assert run(prog, s)[0] == W          # SS <= FL always
    # SS equals exactly sonar 18 here: compare with FR (15..18) both ways
    assert run("(IFLTE SS FR TL TR)", s)[0] == W
    assert run("(IFLTE FR SS TL TR)", s)[0] == W
    s[17] = 5.0
    assert run("(IFLTE FR SS TL TR)", s)[0] == -W


def test_edg_and_msd_constants():
    assert (EDG_M, MSD_M) == (0.50, 0.70)
    assert run("(IFLTE EDG MSD TL TR)", sonar())[0] == W
    assert run("(IFLTE MSD EDG TL TR)", sonar())[0] == -W
    assert run("(IFLTE MSD FM TL TR)", sonar(s11=0.7))[0] == W
    assert run("(IFLTE MSD FM TL TR)", sonar(s11=0.6999))[0] == -W


def test_command_carried_over_when_no_motor_terminal_runs():
    for turn in (W, 0.0, -W, 0.123):
        assert run("(IFLTE FL FR EDG MSD)", sonar(), turn=turn) == (turn, 4)
        assert run("SS", sonar(), turn=turn) == (turn, 1)
    c = Controller("(IFLTE FM MSD TL SS)")
    assert c.turn_rps == 0.0                       # start of a case
    near, far = sonar(s12=0.5), sonar()
    assert [c.step(far), c.step(near), c.step(far), c.step(far)] == [0.0, W, W, W]
    c.reset()
    assert c.step(far) == 0.0


def test_program_inside_a_population_runs_as_alone():
    rng = np.random.default_rng(5)
    pop = evolve.ramped_half_and_half(evolve.make_rng(5), 40)
    frames, saved = np.zeros(pop.codes.size + 1, np.int64), np.zeros(pop.codes.size + 1)
    for _ in range(5):
        s = rng.uniform(0.3, 5.267, 24)
        for i in range(len(pop)):
            p = Program.from_codes(pop.program(i))
            alone = execute(p.codes, p.spans, 0, s, 0.1, W, frames, saved)
            inside = execute(pop.codes, pop.spans, int(pop.offsets[i]), s, 0.1, W, frames, saved)
            assert alone == inside


# --- the compiled interpreter against the reference -------------------------------
programs = strategies.programs(max_leaves=120)
# readings with many ties (to exercise a <= b at equality) and arbitrary ones
readings = st.lists(st.one_of(st.sampled_from([0.5, 0.7, 1.0, 1.5, 2.0]), st.floats(0.0, 5.267)),
                    min_size=24, max_size=24)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(programs, st.lists(readings, min_size=1, max_size=8), st.sampled_from([0.0, W, -W]))
def test_compiled_agrees_with_reference_on_random_trees(codes, sonars, turn0):
    p = Program.from_codes(codes)
    ref = Reference(codes, W)
    frames, saved = np.zeros(len(codes) + 1, np.int64), np.zeros(len(codes) + 1)
    turn_c = turn_r = turn0
    for s in sonars:
        s = np.array(s)
        turn_c, nodes_c = execute(p.codes, p.spans, 0, s, turn_c, W, frames, saved)
        turn_r, nodes_r = ref.step(s, turn_r)
        assert (turn_c, nodes_c) == (turn_r, nodes_r)


def test_compiled_agrees_with_reference_on_thousands_of_population_trees():
    rng = np.random.default_rng(11)
    pop = evolve.ramped_half_and_half(evolve.make_rng(11), 2000)
    frames, saved = np.zeros(pop.codes.size + 1, np.int64), np.zeros(pop.codes.size + 1)
    sonars = rng.uniform(0.2, 5.267, (4, 24))
    sonars[1, ::3] = 0.7                                   # ties with MSD
    sonars[2] = np.round(sonars[2])                        # ties among sonars
    mismatches = 0
    for i in range(len(pop)):
        ref = Reference(pop.program(i), W)
        turn_c = turn_r = 0.0
        for s in sonars:
            turn_c, nc = execute(pop.codes, pop.spans, int(pop.offsets[i]), s, turn_c, W, frames, saved)
            turn_r, nr = ref.step(s, turn_r)
            mismatches += (turn_c, nc) != (turn_r, nr)
    assert mismatches == 0


# --- deep and large trees ----------------------------------------------------------
def _chain(depth, left=False):
    """PROGN2 chain of the given depth ending in TR; every level also runs TL."""
    if left:
        return "(PROGN2 " * depth + "TR" + " TL)" * depth
    return "(PROGN2 TL " * depth + "TR" + ")" * depth


def test_depth_17_tree():
    # nested IFLTEs, each taking c: depth 17, the innermost c is TR
    text = "(IFLTE EDG MSD " * 17 + "TR" + " TL)" * 17
    p = Program.parse(text)
    assert p.depth == 17
    assert run(text, sonar()) == (-W, 17 * 3 + 1)


def test_tree_with_thousands_of_nodes():
    rng = evolve.make_rng(2)
    codes = evolve.full(rng, 6)
    while len(codes) < 2000:
        codes = evolve.full(rng, 6)
    ref = Reference(codes, W)
    p = Program.from_codes(codes)
    c = Controller(p, W)
    for s in np.random.default_rng(3).uniform(0.3, 5.0, (5, 24)):
        turn_r, _ = ref.step(s, c.turn_rps)
        assert c.step(s) == turn_r


@pytest.mark.parametrize("left", [False, True])
def test_depth_5000_chain_runs_without_recursion(left):
    text = _chain(5000, left)
    p = Program.parse(text)
    assert p.depth == 5000 and p.size == 10001
    turn, nodes = run(text, sonar())
    assert nodes == 10001
    assert turn == (W if left else -W)     # the last motor terminal executed
    assert Controller(p).step(sonar()) == turn
