"""Issue 11: the base's clock found out, not assumed; bad bases refused; lockstep determinism; an
emulated evolution that pauses and resumes ends exactly where an uninterrupted one does.

Everything here runs on the virtual clock (gprobot/b21/lockstep.py): no wall clock, no sleeps."""
from __future__ import annotations

import json

import numpy as np
import pytest

from gprobot import cli
from gprobot.b21 import lockstep
from gprobot.b21.baseclock import BaseClockError, measure_clock
from gprobot.b21.bridge import Bridge
from gprobot.b21.emulator import Emulator
from gprobot.b21.faults import Fault
from gprobot.b21.reasons import Cause
from gprobot.errors import SafetyStop, UsageError
from gprobot.interpreter import Controller
from gprobot.runlog import read_runlog

PROG = "(IFLTE FR FL TL TR)"
UNITS = (1e-6, 1e-5, 1e-4, 1e-3)


def stream_samples(unit, speed=1.0, n=60, start=123456, seed=0, starve_at=None):
    """Reports of 3 streams every 25 ms, received after a random delay (a loaded host) and, from
    ``starve_at`` on, 0.2 s late (a starved reader)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        t = 10.0 + 0.025 * k
        delay = float(rng.exponential(0.004)) + (0.2 if starve_at is not None and k >= starve_at else 0.0)
        ts = (start + int(np.floor(t * speed / unit))) & 0xFFFFFFFF
        out.append((("sonar", "odometry0", "bumpers")[k % 3], ts, t + delay))
    return out


@pytest.mark.parametrize("unit", UNITS)
@pytest.mark.parametrize("starve_at", [None, 45])
def test_the_clock_unit_is_measured_from_the_reports(unit, starve_at):
    fit = measure_clock(stream_samples(unit, starve_at=starve_at))
    assert fit.unit_s == unit
    assert fit.ticks_per_s == pytest.approx(1 / unit, rel=0.3)
    assert fit.periods_s["sonar"] == pytest.approx(0.075, abs=2 * unit)
    assert fit.header()["unit_s"] == unit


def test_the_clock_measurement_unwraps_32_bits():
    fit = measure_clock(stream_samples(1e-6, start=2 ** 32 - 10 ** 4 - int(10.0e6)))
    assert fit.unit_s == 1e-6 and fit.periods_s["odometry0"] == pytest.approx(0.075, abs=1e-5)


@pytest.mark.parametrize("unit, speed, kind", [(2e-6, 1.0, "none_fits"), (1e-9, 1.0, "none_fits"),
                                               (1e-2, 1.0, "none_fits"), (1e-6, 0.0, "not_advancing"),
                                               (1e-6, -1.0, "backwards")])
def test_a_clock_that_fits_no_unit_does_not_advance_or_runs_backwards_is_refused(unit, speed, kind):
    with pytest.raises(BaseClockError) as e:
        measure_clock(stream_samples(unit, speed))
    assert e.value.kind == kind and "\n" not in str(e.value)


def lockstep_emulator(**kw):
    emu = Emulator("corridor", transport="lockstep", **kw)
    return emu, emu.start()


@pytest.mark.parametrize("unit", UNITS)
def test_freshness_is_judged_in_the_measured_unit(unit, tmp_path):
    """The issue's failure: a base stamping in ms stopped every run after 0.35 s."""
    emu, url = lockstep_emulator(clock_unit_s=unit, seed=3)
    try:
        with Bridge(url, start_pose=emu.sim.pose) as br:
            assert br.clock_fit.unit_s == unit
            res = br.run_case(Controller(PROG), 0, tmp_path / "ok.jsonl", time_limit_s=3.0)
            assert res.reason == "time_limit"
            assert read_runlog(tmp_path / "ok.jsonl").header["base_clock"]["unit_s"] == unit

            def stall(k, t):
                if k == 5:
                    stall.rec = emu.inject(Fault("stall", params={"stream": "odometry"}))
            res = br.run_case(Controller(PROG), 1, None, time_limit_s=3.0, on_period=stall)
            assert res.cause == Cause.ODOMETRY_STALE
            # stale after 0.35 s of base time (+ at most a watchdog tick), not 1000x sooner or later
            age = res.abort.t_trip - float(np.min(emu.last_odo))
            assert br.th.odometry_stale_s <= age <= br.th.odometry_stale_s + br.th.watchdog_tick_s + 1e-9
            assert emu.unsafe == []
    finally:
        emu.stop()


@pytest.mark.parametrize("query, word", [("clock_speed=0", "does not advance"), ("clock_speed=-1", "backwards"),
                                         ("clock_unit=2e-6", "fits none of")])
def test_cli_refuses_a_bad_base_clock_with_one_line_and_exit_2(query, word, tmp_path, capsys):
    assert cli.main(["run", PROG, "--port", f"emulate://corridor?{query}", "--log", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and word in err[0] and "refusing to start" in err[0]


def test_a_base_that_answers_nothing_or_garbage_is_refused(tmp_path):
    clock = lockstep.VirtualClock()
    url, line = lockstep.open_channel(clock)                 # nobody behind the line
    with pytest.raises(UsageError, match="no valid rFLEX frames"):
        Bridge(url)
    rng = np.random.default_rng(0)
    url2, line2 = lockstep.open_channel(clock)
    clock.every(0.01, lambda t: line2.to_host.extend(rng.integers(0, 256, 64, dtype=np.uint8).tobytes()))
    with pytest.raises(UsageError, match="no valid rFLEX frames"):
        Bridge(url2)
    lockstep.close_channel(url)
    lockstep.close_channel(url2)


@pytest.mark.parametrize("fault, cause", [(Fault("clock_backwards", at_s=1.0), Cause.BASE_CLOCK),
                                          (Fault("clock_freeze", at_s=1.0), Cause.ODOMETRY_STALE),
                                          (Fault("stall", at_s=1.0), Cause.LINK_SILENT)])
def test_a_clock_or_base_failing_mid_run_exits_3_with_both_axes_at_0(fault, cause, tmp_path, capsys):
    emu, url = lockstep_emulator(clock_unit_s=1e-3, faults=[fault])
    try:
        assert cli.main(["run", PROG, "--port", url, "--cases", "1", "--log", str(tmp_path)]) == 3
        err = capsys.readouterr().err
        assert "a guard stopped the robot" in err
        last = {}
        for t, axis, v in emu.motion_rx:
            last[axis] = v
        assert last == {0: 0.0, 1: 0.0} and emu.braked and emu.unsafe == []
        assert read_runlog(tmp_path / "case000.jsonl").end["reason"] == cause.end_reason
    finally:
        emu.stop()


def test_lockstep_runs_are_identical_whatever_the_load(tmp_path):
    """The same session twice: byte-identical run logs (but the creation time)."""
    texts = []
    for k in range(2):
        emu, url = lockstep_emulator(clock_unit_s=1e-4, seed=7, clock_start=99,
                                     faults=[Fault("near_obstacle", at_s=4.0, params={"sonar": 3})])
        with Bridge(url, start_pose=emu.sim.pose) as br:
            br.run_case(Controller(PROG), 0, tmp_path / f"a{k}.jsonl", time_limit_s=6.0)
            br.reposition()
            br.run_case(Controller("(PROGN2 TL FM)"), 1, tmp_path / f"b{k}.jsonl", time_limit_s=3.0)
        emu.stop()
        lines = []
        for name in ("a", "b"):
            for line in (tmp_path / f"{name}{k}.jsonl").read_text().splitlines():
                d = json.loads(line)
                d.pop("created", None)
                lines.append(d)
        texts.append(lines)
    assert texts[0] == texts[1]
    assert len(texts[0]) > 30 and any((d.get("end") or {}).get("reason") == "sonar_abort" for d in texts[0])


def test_typed_reasons_decide_what_counts():
    assert Cause.SONAR_RANGE.counts and Cause.BUMPER.counts and Cause.CONTROLLER_OVERRUN.counts
    assert not Cause.ODOMETRY_STALE.counts and not Cause.BASE_CLOCK.counts and not Cause.OPERATOR.counts
    assert Cause.BASE_CLOCK.end_reason == "watchdog" and Cause.LINK_SILENT.end_reason == "link_lost"
    err = SafetyStop("x", reason=Cause.LINK_DOWN)
    assert err.reason is Cause.LINK_DOWN and err.exit_code == 3


def test_an_emulated_evolution_with_faults_and_pauses_ends_as_one_without(tmp_path):
    """Random stopping faults pause the run (SafetyStop, exit 3); each resume drives only what is
    missing; the result is exactly that of a run with no faults and no pauses."""
    from gprobot import evolve
    from gprobot.b21.robot_fitness import make_robot_fitness
    from gprobot.config import GPConfig
    cfg = GPConfig(population=4, generations=2, fitness_cases=2, tournament_size=2)

    def run(url, out):
        pauses = 0
        while True:
            fit = make_robot_fitness(url, out, cases=2, env_name="corridor", time_limit_s=2.0)
            try:
                res = evolve.run(cfg, fit, 11, out, resume=(out / "checkpoint.npz").exists())
                return res, pauses, fit.journal
            except SafetyStop as exc:
                assert exc.reason is None or not exc.reason.counts    # None: a faulted attempt that ran out
                pauses += 1
                assert pauses < 60
            finally:
                fit.close()
    plain, p0, _ = run("emulate://corridor?seed=5", tmp_path / "plain")
    faulty, p1, journal = run("emulate://corridor?seed=5&random_faults=1200", tmp_path / "faulty")
    assert p0 == 0 and p1 >= 3
    assert faulty.best_program == plain.best_program and faulty.best_raw == plain.best_raw
    assert faulty.history == plain.history
    lines = [json.loads(x) for x in (tmp_path / "faulty" / "robot_journal.jsonl").read_text().splitlines()]
    keys = [(e["generation"], e["individual"], e["case"]) for e in lines]
    assert len(keys) == len(set(keys)) == 2 * 4 * 2           # nothing evaluated twice, nothing lost
    assert len(list((tmp_path / "faulty").rglob("*.unfinished-*"))) == p1


def test_one_impossible_timestamp_refreshes_nothing_three_in_a_row_are_a_clock_jump():
    """A corrupted frame whose checksum still matches (1 in 256) must not poison the clock."""
    from gprobot.b21.baseclock import JUMP_REPORTS, BaseTime
    bt = BaseTime()
    bt.set_unit(1e-6)
    t = 5.0
    for _ in range(20):
        assert bt.data_time(int(t * 1e6), t + 0.002) == pytest.approx(t + 0.002, abs=1e-9)   # offset: 2 ms
        t += 0.025
    assert bt.data_time(int(t * 1e6) ^ 0x40000000, t) == -np.inf     # from the far future: ignored
    assert bt.backwards is None and bt.implausible == 1
    assert bt.data_time(int(t * 1e6), t + 0.002) == pytest.approx(t + 0.002, abs=1e-9)      # unharmed
    for k in range(JUMP_REPORTS):                                      # the clock really jumped 100 s back
        t += 0.025
        assert bt.data_time(int((t - 100.0) * 1e6), t + 0.002) == -np.inf
        assert (bt.backwards is not None) == (k == JUMP_REPORTS - 1)
