"""The foreign pseudo-reality generator (docs/foreign.md): independence, format, physics."""
from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

from gprobot import runlog
from gprobot.errors import UsageError
from gprobot.foreign import EFFECT_NAMES, draw_case, generate, parse_spec
from gprobot.foreign import constants as C
from gprobot.foreign import effects as E
from gprobot.foreign import generator as G
from gprobot.foreign import physics as P
from gprobot.foreign.__main__ import main as cli_main
from gprobot.foreign.environment import load_environment
from gprobot.gap import truth
from gprobot.interpreter import Program

PKG = Path(__file__).resolve().parents[1] / "gprobot" / "foreign"
CENTRING = "(IFLTE FR FL TL TR)"
FORBIDDEN = ("gprobot.sim", "gprobot.gap", "gprobot.b21", "gprobot.config")
ALLOWED = ("gprobot.gap.truth",)


def forbidden_imports(source: str, module: str) -> list[str]:
    """Modules imported by ``source`` (the module ``module``) that the generator must not use."""
    bad = []
    pkg = module.split(".")
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = ".".join(pkg[:len(pkg) - node.level] + ([node.module] if node.module else [])) \
                if node.level else node.module
            names = [f"{base}.{a.name}" for a in node.names] + [base]
            if any(n in ALLOWED for n in names):
                names = [n for n in names if n in ALLOWED]
        else:
            continue
        for n in names:
            if n not in ALLOWED and any(n == f or n.startswith(f + ".") for f in FORBIDDEN):
                bad.append(n)
    return bad


def test_no_forbidden_imports():
    files = sorted(PKG.glob("*.py"))
    assert len(files) >= 5
    for f in files:
        # the package's __init__ resolves relative imports like a module inside it
        assert forbidden_imports(f.read_text(), "gprobot.foreign." + f.stem) == [], f.name


def test_import_checker_catches_what_it_should():
    m = "gprobot.foreign.x"
    assert forbidden_imports("from ..sim import kernel", m) == ["gprobot.sim.kernel", "gprobot.sim"]
    assert forbidden_imports("import gprobot.config", m) == ["gprobot.config"]
    assert forbidden_imports("from gprobot.gap.fit import x", m)
    assert forbidden_imports("from ..gap import replay", m)
    assert forbidden_imports("from ..gap import truth", m) == []
    assert forbidden_imports("from .. import runlog, interpreter", m) == []


def test_constants_match_the_spec_numbers():
    # written down again from the B21 spec (docs/conventions.md): sonar 12 at +7.5 deg, 13 at -7.5, 6 at +97.5, 18 at -82.5
    for k, deg in ((1, 172.5), (6, 97.5), (12, 7.5), (13, -7.5), (18, -82.5)):
        assert math.isclose(C.sonar_bearing_rad(k), deg * C.DEG)
    assert C.SONAR_MAX_M == 5.267 and C.SUBSTEPS_PER_PERIOD * C.SUBSTEP_S == pytest.approx(C.CONTROL_PERIOD_S)


# --- logs -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def null_logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("foreign") / "null"
    paths = generate([CENTRING, "(IFLTE FM MSD TL (IFLTE FR FL TL TR))"], "none", 2, d, seed=3,
                     time_limit_s=30.0, created="2026-12-15T00:00:00Z")
    return d, paths


def test_logs_are_shared_format_and_accepted_by_the_diagnosis(null_logs):
    from gprobot.gap.replay import load_logs
    d, paths = null_logs
    assert [p.name for p in paths] == ["run-p00-r000.jsonl", "run-p00-r001.jsonl",
                                       "run-p01-r000.jsonl", "run-p01-r001.jsonl"]
    for p in paths:
        lg = runlog.read_runlog(p)
        assert lg.complete and lg.source == "foreign" and lg.header["generator"] == "foreign"
        assert lg.header["pose_sources"] == ["odometry", "tracker"]
        assert lg.n >= 2 and np.all(lg.tracker[:, :2] > -1) and not np.isnan(lg.odometry).any()
        ok = ~lg.sonar_null
        assert np.allclose(lg.sonar[ok] * 1000, np.round(lg.sonar[ok] * 1000), atol=1e-6)   # 1 mm
        assert lg.sonar[lg.sonar_null].size == 0 or np.all(lg.sonar[lg.sonar_null] == 5.267)
    ls = load_logs([str(d)])
    assert ls is not None
    # run r starts alike for every program, and inside the free space with the clearance
    env = load_environment("corridor")
    a, b = runlog.read_runlog(paths[0]), runlog.read_runlog(paths[2])
    assert np.array_equal(a.start_pose, b.start_pose)
    assert P.nearest_wall(env.segments, *a.start_pose[:2]) >= C.START_CLEARANCE_M
    doc = truth.unseal(d.with_name("null.truth.json"))
    assert doc["generator"] == "foreign" and doc["effects"] == "none" and doc["effect_list"] == []
    assert doc["logs"] == [p.name for p in paths] and doc["seed"] == 3
    for name, nz in doc["nuisances"]["odometry"].items():
        assert 0.01 <= abs(nz["distance_scale"] - 1) <= 0.02 + 1e-12
        assert 0.01 <= abs(nz["turn_scale"] - 1) <= 0.02 + 1e-12
        assert 0.005 * C.DEG <= abs(nz["heading_drift_rps"]) <= 0.02 * C.DEG


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path, null_logs):
    _, paths = null_logs
    again = generate([CENTRING, "(IFLTE FM MSD TL (IFLTE FR FL TL TR))"], "none", 2, tmp_path / "a",
                     seed=3, time_limit_s=30.0, created="2026-12-15T00:00:00Z")
    assert [p.read_bytes() for p in again] == [p.read_bytes() for p in paths]
    other = generate([CENTRING], "none", 1, tmp_path / "b", seed=4, time_limit_s=30.0,
                     created="2026-12-15T00:00:00Z")
    assert other[0].read_bytes() != paths[0].read_bytes()


def test_null_centring_survives_and_reads_like_gprobots_simulator():
    from gprobot.sim.robot import SimRobot
    env = load_environment("corridor")
    prog = Program.parse(CENTRING)
    robot = SimRobot("corridor")
    diffs = []
    for r in range(3):
        res = G.simulate(prog, env, G.start_pose(env, 0, r), (), 600, 1, None)
        assert res["reason"] == "time_limit" and res["steps"] == 600
        for k in range(0, res["steps"], 7):
            robot.reset(res["pose"][k])
            diffs.append(robot.sonar() - res["sonar"][k])
    d = np.abs(np.array(diffs))
    # 17 rays per cone against gprobot's 5, rounded to 1 mm: close but not equal
    assert np.median(d) < 0.01 and np.percentile(d, 90) < 0.03
    assert np.mean(d > 0) > 0.5


def test_tracker_and_odometry_nuisances(null_logs):
    _, paths = null_logs
    env = load_environment("corridor")
    lg = runlog.read_runlog(paths[0])
    res = G.simulate(Program.parse(CENTRING), env, lg.start_pose, (), lg.n, G._run_key(3, 0, 0),
                     G.nuisances(3, 0, 0, None))
    err = lg.tracker - res["pose"]
    assert np.std(err[:, :2]) == pytest.approx(C.TRACKER_SIGMA_M, rel=0.15)
    assert np.std(err[:, 2]) == pytest.approx(C.TRACKER_SIGMA_RAD, rel=0.15)
    assert np.allclose(lg.odometry, res["odometry"], atol=2e-6)
    nz = G.nuisances(3, 0, 0, None)
    true_len = np.sum(np.hypot(*np.diff(res["pose"][:, :2], axis=0).T))
    odo_len = np.sum(np.hypot(*np.diff(res["odometry"][:, :2], axis=0).T))
    assert odo_len / true_len == pytest.approx(nz["distance_scale"], abs=2e-3)


# --- effects ------------------------------------------------------------------------
def _poses(n=40, seed=0):
    env = load_environment("corridor")
    return env, [G.start_pose(env, seed, r, clearance_m=0.3) for r in range(n)]


def _fire(env, pose, spec, key=7, s=0):
    fx, group, _ = E.pack(parse_spec(spec))
    rays = P.ray_table(G.BEARINGS, fx[E.BEAM_HALF], C.BEAM_RESOLUTION_DEG * C.DEG)
    out = np.full(C.N_SONAR, C.SONAR_MAX_M)
    P.fire(env.segments, pose[0], pose[1], pose[2], group, -1, rays, G._nominal_rp(), fx,
           np.uint64(key), s, out)
    return out


def test_sensing_effects_change_what_they_should():
    env, poses = _poses()
    nom = np.array([_fire(env, p, "none") for p in poses])
    spec = np.array([_fire(env, p, "specular:critical_deg=20") for p in poses])
    assert np.all(spec >= nom) and np.mean(spec > nom + 0.05) > 0.05          # longer, never shorter
    multi = np.array([_fire(env, p, "specular:critical_deg=20,multipath=1") for p in poses])
    assert np.all(multi >= nom) and np.mean(multi < C.SONAR_MAX_M) > np.mean(spec < C.SONAR_MAX_M)
    blind = np.array([_fire(env, p, "blind:min_m=0.3") for p in poses])
    near = nom < 0.3 + C.RADIUS_M - 0.02
    assert near.any() and np.all(blind[near] > nom[near]) and np.array_equal(blind[nom > 0.6], nom[nom > 0.6])
    wide = np.array([_fire(env, p, "beam:half_deg=35") for p in poses])
    assert np.mean(wide < nom - 0.05) > 0.05 and np.all(wide <= nom + 0.01)
    noise = np.array([_fire(env, p, "noise:sigma_m=0.02,rel=0") for p in poses])
    ok = nom < 4.5
    assert np.std(noise[ok] - nom[ok]) == pytest.approx(0.02, rel=0.2)
    xt = np.array([_fire(env, p, "crosstalk:p=1") for p in poses])
    assert np.all(xt <= nom) and np.mean(xt < nom - 0.05) > 0.05
    lobe = np.array([_fire(env, p, "lobe:width_deg=10") for p in poses])
    assert np.all(lobe >= nom) and np.mean(lobe > nom + 0.05) > 0.05
    reach = 5.0 * 2.0 ** -(15.0 / 10.0) ** 2 + C.RADIUS_M          # even the cone's edge echoes this far
    assert np.array_equal(lobe[nom < reach - 0.002], nom[nom < reach - 0.002])
    dead = np.array([_fire(env, p, "dead_sonar:index=5,stuck_m=1.234") for p in poses])
    assert np.all(dead[:, 4] == 1.234) and np.array_equal(np.delete(dead, 4, 1), np.delete(nom, 4, 1))


def test_side_lobe_and_absorption_change_what_they_should():
    env, poses = _poses()
    nom = np.array([_fire(env, p, "none") for p in poses])
    side = np.array([_fire(env, p, "side_lobe:angle_deg=30,range_m=1.0") for p in poses])
    # only ever shorter, and only to an echo nearer than the lobe's range (from the centre)
    assert np.all(side <= nom) and np.mean(side < nom - 0.05) > 0.02
    assert np.all(side[side < nom - 1e-9] <= 1.0 + C.RADIUS_M + 0.001)     # + the 1 mm rounding
    never = np.array([_fire(env, p, "side_lobe:angle_deg=30,range_m=1.0,p=0") for p in poses])
    assert np.array_equal(never, nom)
    absorbed = np.array([_fire(env, p, "absorption:range_m=2.0,exponent=2") for p in poses])
    lost = (absorbed >= C.SONAR_MAX_M) & (nom < C.SONAR_MAX_M)
    # echoes go missing (a reading gets longer or is lost), never appear; near walls are still
    # heard (unless grazing), every wall beyond the head-on range is lost
    assert np.all(absorbed >= nom) and lost.any()
    assert np.mean(absorbed[nom < 0.8] == nom[nom < 0.8]) > 0.95
    assert np.all(lost[(nom > 2.0 + C.RADIUS_M + 0.01) & (nom < C.SONAR_MAX_M)])


def test_dead_sonar_constant_over_a_run(tmp_path):
    paths = generate([CENTRING], "dead_sonar:index=12", 1, tmp_path / "d", time_limit_s=20.0)
    lg = runlog.read_runlog(paths[0])
    assert lg.sonar_null[:, 11].all() and not lg.sonar_null[:, 12].all()


def test_ring_groups_repeat_unfired_sonars_bit_for_bit(tmp_path):
    ring = E.Ring(period_s=0.42, groups=4, interleave=1, order_step=3)
    paths = generate([CENTRING], ring.spec(), 1, tmp_path / "r", time_limit_s=30.0)
    lg = runlog.read_runlog(paths[0])
    group, order = ring.sonar_groups(), ring.firing_order()
    assert list(group[:5]) == [0, 1, 2, 3, 0] and list(order) == [0, 3, 2, 1]
    interval_ms = round(1000 * ring.period_s / ring.groups)
    fired_any = 0
    for k in range(1, lg.n):
        fired = {int(order[n % 4]) for n in range(1, 3000) if 100 * (k - 1) < n * interval_ms <= 100 * k}
        changed = lg.sonar[k] != lg.sonar[k - 1]
        assert set(group[changed]) <= fired, k                  # unfired sonars: bit for bit
        fired_any += bool(changed.any())
    assert fired_any > lg.n // 2
    blocks = E.Ring(period_s=0.5, groups=6, interleave=0, order_step=1)
    assert list(blocks.sonar_groups()[:9]) == [0, 0, 0, 0, 1, 1, 1, 1, 2]


def _heading(spec, program, steps=15):
    env = load_environment("corridor")
    res = G.simulate(Program.parse(program), env, np.array([3.0, 0.78, 0.0]), parse_spec(spec), steps, 1)
    return res


def test_actuation_effects_change_what_they_should():
    w = C.TURN_RATE_RPS
    t = 0.1 * np.arange(15)
    nom = _heading("none", "TL")["pose"][:, 2]
    assert np.allclose(nom, w * t, atol=1e-9)
    lat = _heading("latency:latency_s=0.35", "TL")["pose"][:, 2]
    assert np.allclose(lat, w * np.maximum(t - 0.35, 0), atol=1e-9)       # to the millisecond
    gain = _heading("turn_gain:gain=0.8", "TL")["pose"][:, 2]
    assert np.allclose(gain, 0.8 * w * t, atol=1e-9)
    acc = _heading("accel:rot_rps2=1.0", "TL")["pose"][:, 2]
    ramp = np.where(t <= w, 0.5 * t ** 2, 0.5 * w ** 2 + w * (t - w))        # continuous slew
    assert np.allclose(acc, ramp, atol=2e-3)
    sp = _heading("speed:scale=0.8", "RHALT")["pose"]
    assert np.allclose(sp[:, 0] - 3.0, 0.08 * t, atol=1e-9)
    dec = _heading("speed:scale=1.0,decay_per_min=0.2", "RHALT", steps=30)["pose"]
    tt = 0.1 * np.arange(30)
    assert np.allclose(dec[:, 0] - 3.0, 0.1 * (tt - 0.2 * tt ** 2 / 120.0), atol=1e-6)


def test_odometry_effect_on_top_of_nuisances():
    a = G.nuisances(0, 0, 0, None)
    b = G.nuisances(0, 0, 0, E.Odometry(distance=0.1, heading=-0.05))
    assert b["distance_scale"] == pytest.approx(1.1 * a["distance_scale"])
    assert b["turn_scale"] == pytest.approx(0.95 * a["turn_scale"])


# --- draw_case and bad input ----------------------------------------------------------
def test_draw_case_is_deterministic_and_in_range():
    kinds = set()
    for seed in range(60):
        kind, spec = draw_case(seed)
        assert (kind, spec) == draw_case(seed)
        kinds.add(kind)
        effects = parse_spec(spec)
        assert (spec == "none") == (kind == "null")
        assert len(effects) == {"null": 0, "single": 1, "pair": 2, "outside": 1}[kind]
        for e in effects:
            assert e.in_library == (kind in ("single", "pair"))
            if e.name in G.MAGNITUDES:
                for key, alts in G.MAGNITUDES[e.name].items():
                    assert any(lo <= getattr(e, key) <= hi for lo, hi in alts), spec
    assert kinds == set(G.KINDS)
    assert draw_case(5, "outside")[1].split(":")[0] in ("crosstalk", "dead_sonar")
    assert set(EFFECT_NAMES) >= {"specular", "beam", "noise", "ring", "blind", "latency", "turn_gain",
                                 "speed", "accel", "crosstalk", "dead_sonar"}


@pytest.mark.parametrize("spec, msg", [
    ("wobble:x=1", "unknown effect"), ("ring:groups=5", "divide 24"), ("ring:groups=4,order_step=2", "coprime"),
    ("noise:sigma_m=abc", "must be a number"), ("noise:sigma=0.1", "bad parameter"),
    ("blind:min_m=2", "outside"), ("ring:groups=2.5", "integer"), ("noise;noise", "twice"),
    ("dead_sonar:stuck_m=0.3", "0.45"),
])
def test_bad_effect_specs(spec, msg):
    with pytest.raises(UsageError, match=msg):
        parse_spec(spec)


def test_bad_generate_input(tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x.txt").write_text("x")
    cases = [(dict(programs=["(IFLTE FR"]), "program 0"), (dict(runs=0), "runs"),
             (dict(log_dir=tmp_path / "full"), "not an empty directory"), (dict(time_limit_s=0.0), "time limit"),
             (dict(env="nowhere"), "no environment"), (dict(programs=[]), "at least one program"),
             (dict(seed=-1), "seed"), (dict(effects=[E.Noise(), E.Noise()]), "distinct")]
    for kw, msg in cases:
        args = dict(programs=[CENTRING], effects="none", runs=1, log_dir=tmp_path / "new")
        args.update(kw)
        with pytest.raises(UsageError, match=msg):
            generate(**args)
    assert not (tmp_path / "new").exists()


def test_cli_one_line_errors_and_a_blind_case(tmp_path, capsys):
    assert cli_main([CENTRING, "--effects", "ring:groups=7", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "groups must divide 24" in err
    assert cli_main([CENTRING, "--blind", "11", "--kind", "outside", "--runs", "1", "--time-limit", "3",
                     "--out", str(tmp_path / "b"), "--no-tracker", "--quiet"]) == 0
    doc = truth.unseal(tmp_path / "b.truth.json")
    assert doc["kind"] == "outside" and doc["effects"] == E.format_spec(parse_spec(draw_case(11, "outside")[1]))
    lg = runlog.read_runlog(tmp_path / "b" / "run-p00-r000.jsonl")
    assert lg.tracker is None and lg.header["time_limit_s"] == 3.0


def test_a_noise_seed_redraws_the_nuisances_from_the_same_start_poses(tmp_path):
    """A second realisation of the same runs: same start poses, other odometry errors and tracker."""
    kw = dict(seed=3, time_limit_s=5.0, created="2026-12-15T00:00:00Z")
    a = generate([CENTRING], "noise:sigma_m=0.02,rel=0", 1, tmp_path / "a", **kw)
    b = generate([CENTRING], "noise:sigma_m=0.02,rel=0", 1, tmp_path / "b", noise_seed=99, **kw)
    la, lb = runlog.read_runlog(a[0]), runlog.read_runlog(b[0])
    assert np.array_equal(la.start_pose, lb.start_pose)
    assert not np.array_equal(la.sonar, lb.sonar) and not np.array_equal(la.tracker, lb.tracker)
    with pytest.raises(UsageError, match="noise_seed"):
        generate([CENTRING], "none", 1, tmp_path / "c", noise_seed=-1, **kw)
