"""The learned effect (docs/learned.md): its file, its kernel pieces, its fit from logs, the fallback."""
import json

import numpy as np
import pytest

from gprobot import evolve
from gprobot.config import RobotConfig
from gprobot.errors import UsageError
from gprobot.gap import diagnosis, learn, replay
from gprobot.sim import effects as fx_mod
from gprobot.sim import kernel
from gprobot.sim import learned as L
from gprobot.sim.simulator import Simulator

SHORT = RobotConfig(time_limit_s=30.0)
PROG = "(IFLTE FR FL TL TR)"
PROGS = ["(IFLTE FR FL TL TR)", "(IFLTE FL EDG TR (IFLTE FR EDG TL RHALT))"]
MAXR = RobotConfig().sonar_limit_m


def _tables(edit=None, motion=None):
    """Identity tables (every reading its own simulated one, no residual motion), then ``edit``."""
    t = learn._header_tables(24, MAXR)
    ns, nr, ni, nn = learn._dims(t)
    nq = t["n_quantiles"]
    sens = np.zeros((ns * nr * ni * nn, L.cell_stride(nq)))
    sens[:, 0] = 1.0
    sens[:, L.N_MODES + nq:L.N_MODES + 2 * nq] = MAXR          # (and every cell per ping: last slot 0)
    if edit is not None:
        edit(sens.reshape(ns, nr * ni * nn, L.cell_stride(nq)), nq)
    t["sensing"] = sens.ravel()
    n_mot = L.N_CMD * L.N_CMD * (len(t["in_force_edges"]) + 1)
    t["motion"] = np.zeros(n_mot * 3) if motion is None else np.tile(np.asarray(motion, float), n_mot)
    return t


def _file(tmp_path, name="l.npz", **kw):
    return L.save(tmp_path / name, _tables(**kw), {"test": True})


def test_file_round_trip_and_bad_files(tmp_path):
    t = _tables()
    p = L.save(tmp_path / "a.npz", t, {"why": "test"})
    back, meta = L.load(p)
    assert meta == {"why": "test"}
    assert np.array_equal(L.pack_tail(back), L.pack_tail(t))
    with pytest.raises(UsageError, match="not found"):
        L.load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(UsageError, match="not a learned effect file"):
        L.load(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", __doc__=np.array(json.dumps({"format": "something else"})))
    with pytest.raises(UsageError, match="not a gprobot-learned"):
        L.load(tmp_path / "other.npz")


def test_spec_both_forms_round_trip_and_bad_file(tmp_path):
    p = _file(tmp_path)
    a = fx_mod.parse_spec(f"learned:{p}")
    b = fx_mod.parse_spec(f"learned:file={p}")
    assert a == b and fx_mod.parse_spec(fx_mod.format_spec(a)) == a
    both = fx_mod.parse_spec(f"latency:latency_s=0.3;learned:{p}")
    v = fx_mod.pack(both)
    assert v.shape[0] > fx_mod.N_PARAMS and L.on(v) and v[fx_mod.LATENCY] == 0.3
    with pytest.raises(UsageError, match="not found"):
        fx_mod.parse_spec(f"learned:{tmp_path / 'nope.npz'}")
    with pytest.raises(UsageError, match="needs a file"):
        fx_mod.parse_spec("learned:")


def test_off_the_vector_and_the_simulator_are_unchanged(tmp_path):
    assert fx_mod.pack(()).shape == (fx_mod.N_PARAMS,) and not L.on(fx_mod.pack(()))
    lib = fx_mod.parse_spec("specular:critical_deg=20;noise:sigma_m=0.02;latency:latency_s=0.3")
    assert fx_mod.pack(lib).shape == (fx_mod.N_PARAMS,)
    # identity tables: the learned pieces run, and change nothing, bit for bit
    spec = f"noise:sigma_m=0.02;learned:{_file(tmp_path)}"
    plain = Simulator("corridor", 2, robot=SHORT, effects="noise:sigma_m=0.02", seed=3, memo=False)
    ident = Simulator("corridor", 2, robot=SHORT, effects=spec, seed=3)
    for c in range(2):
        a, b = plain.trajectory(PROG, c), ident.trajectory(PROG, c)
        assert np.array_equal(a.sonar, b.sonar) and np.array_equal(a.pose, b.pose)


def test_sources_in_the_kernel(tmp_path):
    def dead(s, nq):               # sonar 12 (index 11): always the absolute value 1.5 m
        s[11, :, :L.N_MODES] = [0, 0, 0, 0, 0, 1, 0]
        s[11, :, L.N_MODES + nq:L.N_MODES + 2 * nq] = 1.5

    def xtalk(s, nq):              # every sonar reads its i+1 neighbour's simulated reading
        s[:, :, :L.N_MODES] = [0, 0, 1, 0, 0, 0, 0]
    nominal = Simulator("corridor", 1, robot=SHORT).trajectory(PROG, 0)
    d = Simulator("corridor", 1, robot=SHORT, effects=f"learned:{_file(tmp_path, 'd.npz', edit=dead)}")
    td = d.trajectory(PROG, 0)
    assert np.all(td.sonar[:, 11] == 1.5)
    assert np.array_equal(np.delete(td.sonar, 11, 1)[:50], np.delete(nominal.sonar, 11, 1)[:50])
    x = Simulator("corridor", 1, robot=SHORT, effects=f"learned:{_file(tmp_path, 'x.npz', edit=xtalk)}")
    rays = kernel.ray_table(x.bearings, x.rp, x.fx)
    for pose in nominal.pose[:40:7]:
        got, want, scratch = np.empty(24), np.empty(24), np.empty(24)
        kernel.sense(x.world.arrays, *pose, rays, x.rp, x.fx, 0, 0, 5, got, scratch)
        kernel.sense(x.world.arrays, *pose, rays, x.rp, fx_mod.pack(()), 0, 0, 5, want, scratch)
        assert np.array_equal(got, np.roll(want, -1))


def test_motion_piece_moves_by_the_table(tmp_path):
    # +1 mm along the heading every period, nothing else: the path is 1 mm/period longer
    nominal = Simulator("corridor", 1, robot=SHORT).trajectory("TL", 0)
    m = Simulator("corridor", 1, robot=SHORT, effects=f"learned:{_file(tmp_path, motion=(0.001, 0.0, 0.0))}")
    t = m.trajectory("TL", 0)
    k = min(len(t.pose), len(nominal.pose)) - 1
    step = np.hypot(*np.diff(t.pose[:k + 1, :2], axis=0).T)
    step0 = np.hypot(*np.diff(nominal.pose[:k + 1, :2], axis=0).T)
    assert np.allclose(step - step0, 0.001, atol=2e-5)
    assert np.allclose(t.pose[:k + 1, 2], nominal.pose[:k + 1, 2])
    # the emulator's robot (SimRobot, stepped period by period) carries it alike
    from gprobot.sim.robot import SimRobot
    r = SimRobot("corridor", robot=SHORT, effects=m.effects)
    r.reset(t.pose[0])
    for q in range(20):
        r.sonar()
        r.step(float(t.cmd[q, 0]), float(t.cmd[q, 1]))
    assert np.allclose(r.pose, t.pose[20], atol=1e-12)


def test_memo_and_threads_change_nothing(tmp_path):
    def noisy(s, nq):              # a real distribution: draws from the hash
        s[:, :, :L.N_MODES] = [0.6, 0.1, 0.1, 0.05, 0.0, 0.05, 0.1]
        s[:, :, L.N_MODES:L.N_MODES + nq] = np.linspace(-0.05, 0.05, nq)
        s[:, :, L.N_MODES + nq:L.N_MODES + 2 * nq] = np.linspace(1.0, 5.0, nq)
        s[:, :, L.N_MODES + 2 * nq:-1] = np.linspace(0.3, 1.0, nq)
        s[::2, :, -1] = 1.0          # half the sonars draw from the frozen field
    spec = f"learned:{_file(tmp_path, edit=noisy, motion=(0.0005, -0.0002, 0.001))}"
    pop = evolve.ramped_half_and_half(evolve.make_rng(3), 40, 2, 5)
    a = Simulator("corridor", 2, robot=SHORT, effects=spec, seed=4, memo=False).evaluate_cases(pop)
    b = Simulator("corridor", 2, robot=SHORT, effects=spec, seed=4, memo=True).evaluate_cases(pop)
    c = Simulator("corridor", 2, robot=SHORT, effects=spec, seed=4, memo=False, threads=1).evaluate_cases(pop)
    for x in (b, c):
        assert np.array_equal(a.survival_s, x.survival_s) and np.array_equal(a.raw_case, x.raw_case)
    other = Simulator("corridor", 2, robot=SHORT, effects=spec, seed=5, memo=False).evaluate_cases(pop)
    assert not np.array_equal(a.raw_case, other.raw_case)      # the draws are keyed by the seed


@pytest.fixture(scope="module")
def dead_logs(tmp_path_factory):
    from gprobot.foreign import generate
    d = tmp_path_factory.mktemp("dead") / "logs"
    generate(PROGS, "dead_sonar:index=12,stuck_m=0;crosstalk:p=0.4", 2, d, seed=3, time_limit_s=30.0)
    return d


def test_fit_reads_the_dead_sonar_and_the_crosstalk_from_training_runs(dead_logs):
    ls = replay.load_logs([dead_logs])
    train, held, _ = diagnosis.split_runs(ls)
    tables, info = learn.fit(ls, train, (), parts=("sensing",), pose_sigma=(0.005, 0.0087))
    assert info["train_logs"] == [ls.names[j] for j in train] and tables["motion"] is None
    sh = info["sensing"]["source_share"]
    assert sh["sonar-1"] + sh["sonar+1"] > 0.05                # cross-talk: neighbours' echoes
    nq = learn.N_QUANTILES
    _, nr, ni, nn = learn._dims(tables)
    cells = tables["sensing"].reshape(24, nr, ni * nn, L.cell_stride(nq))
    # the dead sonar: an absolute "no echo" where the simulator gives an echo (but in the
    # cells too sparse for it alone, which back off to every sonar's) ...
    dead = cells[11, :-1, :, L.MODE_ABS] > 0.99
    assert dead[:3].all()                 # the ranges below 1.3 m, which these short runs cover well
    assert np.all(cells[11, :-1, :, L.N_MODES + nq:L.N_MODES + 2 * nq][dead] >= MAXR - 1e-6)
    assert np.all(cells[:11, :-1, :, L.MODE_ABS].mean(axis=(1, 2)) < 0.2)          # ... the others not
    fx1 = np.concatenate([fx_mod.pack(()), L.pack_tail(tables)])
    hrows = ls.rows(held)
    assert np.mean(learn.expected_readings(ls, fx1, hrows)[:, 11] >= MAXR - 0.01) > 0.95   # held out too
    q0 = learn.prediction_quality(ls, held, fx_mod.pack(()))
    q1 = learn.prediction_quality(ls, held, fx1)
    assert q1["r2_readings"] > q0["r2_readings"] + 0.2         # held out: better readings
    assert q1["r2_next_world_dx"] == q0["r2_next_world_dx"]   # no motion learned, none changed


def test_fit_motion_recovers_a_speed_scale(tmp_path):
    from gprobot.gap import recorder
    d = tmp_path / "logs"
    recorder.record(PROGS, fx_mod.parse_spec("speed:scale=0.9"), 2, d, seed=1, time_limit_s=30.0)
    ls = replay.load_logs([d])
    train, held, _ = diagnosis.split_runs(ls)
    tables, info = learn.fit(ls, train, (), parts=("motion",))
    along = tables["motion"].reshape(-1, 3)[:, 0]
    kept = along[along != 0.0]
    assert len(kept) and np.allclose(kept, -0.001, atol=2e-4)   # 10 % of 0.1 m/s over 0.1 s
    assert info["motion"]["cells_by_level"]["all"] > 0           # unseen command histories back off
    fx1 = np.concatenate([fx_mod.pack(()), L.pack_tail(tables)])
    r0 = learn.motion_residual(ls, fx_mod.pack(()))
    r1 = learn.motion_residual(ls, fx1)
    h = np.isin(ls.log_of, held) & np.isfinite(r0[:, 0])
    # held out (another controller, other command histories): the bias is gone, the tracker noise stays
    assert abs(r0[h, 0].mean()) > 0.008 and abs(r1[h, 0].mean()) < 0.2 * abs(r0[h, 0].mean())


def test_diagnose_falls_back_to_the_learned_effect_and_commands_take_it(dead_logs, tmp_path, capsys):
    from gprobot.cli import main
    out = tmp_path / "learned.npz"
    assert main(["diagnose", str(dead_logs), "--json", "--learned-out", str(out)]) == 0
    doc = json.loads(capsys.readouterr().out)
    lrn = doc["learned"]
    assert doc["verdict"] == "unexplained" and lrn["used"] and lrn["parts_learned"] == ["sensing"] and out.is_file()
    # adopted as the correction only where it brings the training runs' behaviour closer
    rd = lrn["fit"]["readings"]
    g = rd["training_behaviour_gap_m"]
    # point readings only where better than the draws by more than their own noise
    margin = learn.MARGIN_SE * rd["draws_gap_se_m"]
    point = g["point"] < g["draws"] - margin
    assert rd["chosen"] == ("point" if point else "draws") and rd["draws_gap_se_m"] >= 0.0
    assert lrn["adopted"] == (g[rd["chosen"]] < g["base"] - margin)
    assert doc["model_used"] == ("learned" if lrn["adopted"] else "library")
    assert lrn["file"] == str(out.resolve()) and lrn["spec"].endswith(f"learned:file={out.resolve()}")
    lv = lrn["closure_heldout"]
    for k in ("sonar_mean_abs_m", "motion_rms_heading_rad", "survival_gap_s", "fitness_gap", "path_distance_m",
              "rank_correlation"):
        assert k in lv and k in lrn["library_closure_heldout"]
    assert lv["sonar_mean_abs_m"]["after"] < 0.5 * lv["sonar_mean_abs_m"]["before"]
    assert set(lrn["prediction_heldout"]) == {"nominal", "library", "learned"}
    # the same file in the other commands, through the one parse/pack path
    spec = f"learned:{out}"
    assert main(["eval", PROG, "--effects", spec, "--json"]) == 0
    assert spec.split(":", 1)[1] in json.loads(capsys.readouterr().out)["effects"]
    assert main(["evolve", "--population", "8", "--generations", "1", "--effects", spec, "--out",
                 str(tmp_path / "run")]) == 0
    assert main(["record", PROG, "--effects", spec, "--runs", "1", "--time-limit", "5", "--log",
                 str(tmp_path / "rec")]) == 0
    assert main(["sample", "-n", "6", "--effects", spec, "--no-progress"]) == 0
    capsys.readouterr()


def test_an_identified_library_effect_wins(tmp_path):
    from gprobot.gap import recorder
    d = tmp_path / "logs"
    recorder.record(PROGS, fx_mod.parse_spec("specular:critical_deg=25"), 2, d, seed=2, time_limit_s=30.0)
    doc = diagnosis.diagnose([d], learned_out=tmp_path / "l.npz").doc
    assert doc["verdict"] == "identified" and doc["effects"][0]["name"] == "specular"
    assert doc["model_used"] == "library" and not doc["learned"]["used"] and not (tmp_path / "l.npz").exists()


def test_healthy_sonars_along_a_wall_are_not_taken_for_stuck(tmp_path):
    """A sonar square to a wall the robot drives along reads nearly the same all the time,
    while the simulator at the noisy logged poses spreads by the pose noise: that is not a
    stuck sonar, and the learned model must leave its readings to the simulator."""
    from gprobot.gap import recorder
    d = tmp_path / "logs"
    recorder.record(PROGS, fx_mod.parse_spec("dead_sonar:sonar=12"), 2, d, seed=10, time_limit_s=60.0)
    ls = replay.load_logs([d])
    train, held, _ = diagnosis.split_runs(ls)
    tables, _ = learn.fit(ls, train, (), parts=("sensing",), pose_sigma=(0.005, 0.005))
    fx1 = np.concatenate([fx_mod.pack(()), L.pack_tail(tables)])
    rows = ls.rows(held)
    S = replay.predict_sonar(ls, fx_mod.pack(()), rows)
    E = learn.expected_readings(ls, fx1, rows)
    healthy = np.arange(24) != 11
    assert np.mean(np.abs(E[:, healthy] - S[:, healthy]) < 0.01) > 0.99
    assert np.mean(E[:, 11] >= MAXR - 0.01) > 0.95              # and the dead one is still read as dead


def test_a_learned_dead_sonar_the_controller_reads_is_adopted_and_closes_the_behaviour(tmp_path):
    """Sonar 16 (one of FR's) stuck at 0.6 m: the controllers turn differently; the learned
    model reads it from the training runs, helps their behaviour, is adopted, and closes the
    held-out behavioural gap."""
    from gprobot.foreign import generate
    d = tmp_path / "logs"
    generate(PROGS, "dead_sonar:index=16,stuck_m=0.6", 2, d, seed=3, time_limit_s=30.0)
    doc = diagnosis.diagnose([d]).doc
    lrn = doc["learned"]
    assert doc["verdict"] == "unexplained" and lrn["adopted"] and doc["model_used"] == "learned"
    g = lrn["fit"]["readings"]["training_behaviour_gap_m"]
    assert min(g["draws"], g["point"]) < 0.2 * g["base"]
    lv = lrn["closure_heldout"]
    assert lv["fitness_gap"]["before"] > 0.05 and lv["fitness_gap"]["after"] < 0.2 * lv["fitness_gap"]["before"]
    assert lv["path_distance_m"]["after"] < 0.2 * lv["path_distance_m"]["before"]


def _training_cells(ls, train, pose_sigma):
    """A sensing fit on the training logs, and each training reading's cell in it: ``(tables,
    rows, S, fx1, cells)`` (S: the nominal simulator's readings at the logged poses)."""
    tables, _ = learn.fit(ls, train, (), parts=("sensing",), pose_sigma=pose_sigma)
    rows = ls.rows(train)
    S = replay.predict_sonar(ls, fx_mod.pack(()), rows)
    fx1 = learn._fx_with(fx_mod.pack(()), tables)
    cells = np.empty(S.shape, dtype=np.int64)
    learn._cells(ls.world.arrays, np.ascontiguousarray(ls.poses[rows]), np.ascontiguousarray(S),
                 kernel.ray_table(ls.bearings, ls.rp, fx_mod.pack(())), ls.rp[kernel.RP_RADIUS],
                 ls.rp[kernel.RP_MAX_TR], fx1, cells)
    return tables, rows, S, fx1, cells


def _drawn_as_logged(ls, train, tables, sigma, seed=1):
    """The fitted model's readings as the logs have them: drawn at the logged poses moved by
    the pose noise ``sigma`` (the logged pose is the true one plus the tracker's noise), for
    comparison, as the logs, with the simulator at the logged poses.  ``(S, logged, drawn)``."""
    rows = ls.rows(train)
    f0 = fx_mod.pack(())
    S = replay.predict_sonar(ls, f0, rows)
    fx1 = learn._fx_with(f0, tables)
    rng = np.random.default_rng(seed)
    P = np.ascontiguousarray(ls.poses[rows] + rng.normal(size=(len(rows), 3)) * np.array([sigma[0], sigma[0], sigma[1]]))
    S_p = np.ascontiguousarray(replay.predict_sonar_at(ls, f0, rows, P))
    cells = np.empty(S.shape, dtype=np.int64)
    learn._cells(ls.world.arrays, P, S_p, kernel.ray_table(ls.bearings, ls.rp, f0), ls.rp[kernel.RP_RADIUS],
                 ls.rp[kernel.RP_MAX_TR], fx1, cells)
    U = rng.uniform(size=S.shape + (2,))
    drawn = np.array([[L.draw_reading(fx1, S_p[k], i, cells[k, i], U[k, i, 0], U[k, i, 1]) for i in range(24)]
                      for k in range(len(rows))])
    return S, ls.sonar[rows], drawn


def _fitted_as_logged(tmp_path, spec, seed):
    """Record gprobot's logs under ``spec`` (60 s, tracker noise), fit the sensing tables on the
    training runs at that noise, and draw them as the logs have them: ``(S, logged, drawn,
    fit info)``."""
    from gprobot.gap import recorder
    d = tmp_path / "logs"
    recorder.record(PROGS, fx_mod.parse_spec(spec), 2, d, seed=seed, time_limit_s=60.0)
    ls = replay.load_logs([d])
    train, _, _ = diagnosis.split_runs(ls)
    tables, info = learn.fit(ls, train, (), parts=("sensing",), pose_sigma=recorder.TRACKER_SIGMA)
    return (*_drawn_as_logged(ls, train, tables, recorder.TRACKER_SIGMA), info)


def _off_by(S, R, sign, lo=None, hi=None):
    """Share of readings ``R`` lo..hi (default: 3-10 cm) short (sign -1) or long (+1) of ``S``."""
    lo = learn.SUB_JUMP_MIN_M if lo is None else lo
    hi = learn.SELF_TOL_M if hi is None else hi
    e = sign * (R - S)
    return float(np.mean((e > lo) & (e <= hi)))


def test_crosstalk_share_is_read_where_it_shows_and_per_ping_is_not_a_place(tmp_path):
    """gprobot's cross-talk p = 0.4 (sonar i reports sonar i+1's reading, per ping): the
    fitted share of the i+1 source, where a reading from i+1 can be told from the own one,
    is about p in (nearly) every cell - it was diluted in the cells where i+1 mostly reads
    what i reads -, and per-ping draws are not taken for a property of the place: they repeat
    from one period to the next because the geometry that lets them show does (6 % of the
    readings fell in cells flagged persistent, drawn from a field frozen over the place)."""
    from gprobot.gap import recorder
    d = tmp_path / "logs"
    recorder.record(PROGS, fx_mod.parse_spec("crosstalk:p=0.4"), 2, d, seed=9, time_limit_s=60.0)
    ls = replay.load_logs([d])
    train, held, _ = diagnosis.split_runs(ls)
    tables, rows, S, _, cells = _training_cells(ls, train, (0.005, 0.005))
    sens = tables["sensing"].reshape(-1, L.cell_stride(learn.N_QUANTILES))
    seen = np.abs(np.roll(S, -1, axis=1) - S) > learn.SELF_TOL_M      # sonar i+1 reads otherwise
    p_next = sens[cells[seen], 2]                  # the i+1 source's probability where it shows
    assert 0.37 < p_next.mean() < 0.45              # p = 0.4 (0.34 diluted; 0.36 without the pose noise's losses)
    assert np.mean(p_next < 0.2) < 0.03           # diluted cells: few (were 6.5 % of these readings)
    # draws from another source than the own reading that come from a frozen field: few (6 % of
    # all readings fell in cells flagged persistent; 3.8 % now fall in one cell square to a wall,
    # whose other sources hold 1.4 % of its draws)
    other = 1.0 - sens[cells, 0]
    assert np.sum(other * (sens[cells, -1] > 0.5)) / np.sum(other) < 0.02


def test_crosstalk_from_a_neighbour_that_reads_nearly_the_same_is_drawn_from_it(tmp_path):
    """Where sonar i+1 reads only 3-10 cm otherwise, its echoes lie within the own tolerance
    (0.10 m) and were counted as the own source.  Drawn as the logs have them
    (:func:`_drawn_as_logged`), the model gave 2.0 % of the readings 3-10 cm short and 1.6 %
    long, against 5.3 % and 5.2 % in the logs (2.0 % each from the pose noise alone).  A
    reading 3-10 cm off that lies within 1.5 cm of a neighbour's is now that neighbour's, and
    its share is counted where the neighbour reads otherwise by 4.5 cm: drawn at the logs'
    rate, from the neighbour, with no sub-tolerance jumps."""
    S, logged, drawn, info = _fitted_as_logged(tmp_path, "crosstalk:p=0.4", 9)
    for sign in (-1, 1):
        assert _off_by(S, logged, sign) > 0.04
        assert 0.85 < _off_by(S, drawn, sign) / _off_by(S, logged, sign) < 1.15
    assert info["sensing"]["sub_jump_share"] < 0.005


def test_a_neighbour_heard_only_when_nearer_is_not_drawn_when_farther(tmp_path):
    """Foreign cross-talk (a random left or right neighbour, only when it reads nearer): the
    neighbour bins tell which of i-1, i+1 reads nearer, so the fit draws a neighbour about
    p/2 of the time where it is nearer and (almost) never where it is farther; with one bin
    for "either of +-1 nearer" it drew the farther one at 0.017-0.021 per reading."""
    from gprobot.foreign import generate
    progs = PROGS[:1] + ["(IFLTE FM MSD (IFLTE FR FL TL TR) (IFLTE BR EDG TR (IFLTE FR EDG TL RHALT)))"] \
        + PROGS[1:] + ["(IFLTE BL FL FL TL)"]
    d = tmp_path / "logs"
    generate(progs, "crosstalk:p=0.25", 2, d, seed=0, time_limit_s=60.0)
    ls = replay.load_logs([d])
    train, _, _ = diagnosis.split_runs(ls)
    tables, rows, S, _, cells = _training_cells(ls, train, (0.005, 0.005))
    sens = tables["sensing"].reshape(-1, L.cell_stride(learn.N_QUANTILES))
    for mode, offset in ((2, 1), (1, -1)):
        other = np.roll(S, -offset, axis=1)
        farther, nearer = other - S > learn.SELF_TOL_M, S - other > learn.SELF_TOL_M
        assert sens[cells[farther], mode].mean() < 0.008
        assert 0.09 < sens[cells[nearer], mode].mean() < 0.16         # p / 2 = 0.125


def test_offsets_that_are_only_the_pose_noise_are_not_kept(tmp_path):
    """gprobot's own simulator with a dead sonar: every healthy reading is the simulator's,
    so the only offsets about the own source are what the pose noise does to a cone's
    minimum, and noise.  Kept, they shifted readings by a few mm where a controller compares
    two sonars (a robot square in the corridor: a tie), and a training run that the reality
    and the base end at 57 s ran to 107 s.  Offsets beyond the null's and their errors, with
    one reading per second of a log counted as independent, only:
    (almost) none here; before, most cells had one."""
    from gprobot.gap import recorder
    d = tmp_path / "logs"
    recorder.record(PROGS, fx_mod.parse_spec("dead_sonar:sonar=12"), 2, d, seed=10, time_limit_s=60.0)
    ls = replay.load_logs([d])
    train, _, _ = diagnosis.split_runs(ls)
    tables, info = learn.fit(ls, train, (), parts=("sensing",), pose_sigma=(0.005, 0.0087))
    nq = learn.N_QUANTILES
    sens = tables["sensing"].reshape(24, -1, L.cell_stride(nq))
    healthy = np.arange(24) != 11
    off = sens[healthy][:, :, L.N_MODES]
    assert np.mean(off != 0.0) < 0.01         # (0.75 before, up to 12.5 mm)
    # nor are 3-10 cm readings beyond the null's (1.5 % short and 1.5 % long here, all pose noise)
    assert info["sensing"]["sub_jump_cells"] == 0
    # and the closed loop of the training runs is no farther from their logs than the base's
    fx1 = learn._fx_with(fx_mod.pack(()), tables)
    b0 = replay.behaviour(ls, fx_mod.pack(()), train)
    b1 = replay.behaviour(ls, fx1, train)
    assert np.all(np.abs(b1.sim_survival_s - b1.log_survival_s) <= np.abs(b0.sim_survival_s - b0.log_survival_s))


def test_side_lobe_echoes_off_every_source_are_drawn(tmp_path):
    """gprobot's side lobes (an echo from one ray 30 deg off the axis, nearer than the cone's,
    at p = 0.3 per ping) shorten readings by amounts that match no neighbour's reading.  One
    10-30 cm short was counted as the own source, with the cell's median offset, so the model
    drew such readings at a fifth of the logs' rate (1.7 % against 8.6 %); they are off every
    source now (per cell an absolute value or the own reading plus a jump), and drawn at the
    logs' rate.  Those 3-10 cm short, within the own tolerance, were drawn (as the logs have
    them, :func:`_drawn_as_logged`) at 2.0 % against the logs' 7.0 % (2.0 % from the pose
    noise alone); the excess is now drawn as sub-tolerance jumps, per sensing geometry."""
    S, logged, drawn, info = _fitted_as_logged(tmp_path, "side_lobe", 11)
    assert _off_by(S, logged, -1, 0.10, 0.30) > 0.02           # the side lobes show (0.0000 without them)
    assert 0.85 < _off_by(S, drawn, -1, 0.10, 0.30) / _off_by(S, logged, -1, 0.10, 0.30) < 1.15
    assert _off_by(S, logged, -1) > 0.05
    assert 0.85 < _off_by(S, drawn, -1) / _off_by(S, logged, -1) < 1.15
    assert _off_by(S, drawn, 1) < 1.3 * _off_by(S, logged, 1)       # and not long (1.3 % in the logs)
    assert info["sensing"]["sub_jump_cells"] > 0
