"""Robust draws from a diagnosis that used the learned effect (gprobot/robust.py, docs/robust.md "Draws from a diagnosis")."""
import base64
import json

import numpy as np
import pytest

from gprobot import robust
from gprobot.config import GPConfig, RobotConfig
from gprobot.errors import UsageError
from gprobot.evolve import run
from gprobot.sim import effects as fx
from gprobot.sim.simulator import Simulator
from gprobot.tree import Population

from _robust_util import learned_file, run_tiny_experiment

SHORT = RobotConfig(time_limit_s=10.0)
PROGRAMS = ["(IFLTE FR FL TL TR)", "(IFLTE FL EDG TR (IFLTE FR EDG TL RHALT))", "(PROGN2 FM TR)"]
#: an unexplained diagnosis: the library part it fitted (noise, with uncertainties) and its learned fit
UNEXPLAINED = {"verdict": "unexplained", "spec": "noise:sigma_m=0.02,rel=0.1",
               "effects": [{"name": "noise", "values": {"sigma_m": 0.02, "rel": 0.1},
                            "uncertainty": {"sigma_m": 0.005, "rel": 0.02}}],
               "ambiguous_with": [], "model_used": "learned", "learned": {"file": "fit.npz", "adopted": True}}


def _write(folder, doc, name="d.json"):
    path = folder / name
    path.write_text(json.dumps(doc))
    return path


def test_draws_carry_the_learned_effect_on_top_of_the_same_library_draws(tmp_path, monkeypatch):
    fit = learned_file(tmp_path)
    path = _write(tmp_path, UNEXPLAINED)
    monkeypatch.chdir(tmp_path.parent)                      # the relative file is read against the diagnosis' folder
    cs = robust.parse(f"{tmp_path.name}/d.json:4", seed=5)
    plain = robust.parse(str(_write(tmp_path, {k: v for k, v in UNEXPLAINED.items() if k != "learned"}
                                    | {"model_used": "library"}, "lib.json")) + ":4", seed=5)
    assert len(cs) == 4 and cs.kinds == ("diagnosis",) * 4
    for with_l, lib in zip(cs.configurations, plain.configurations):
        assert with_l[:-1] == lib and isinstance(with_l[-1], fx.Learned)       # same library draw, learned on top
        assert with_l[-1].file == str(fit.resolve())
    assert len({c[0] for c in cs.configurations}) == 4           # the library part still varies draw to draw
    assert "learned:file=" in cs.specs()[0]
    # stored in a run's settings and read back: the same set, through the --effects parser
    back = robust.from_json(cs.spec, robust.to_json(cs), cs.kinds)
    assert back.configurations == cs.configurations
    assert json.loads(json.dumps(robust.to_json(cs)))[0][-1] == {"effect": "learned", "file": str(fit.resolve())}
    assert path.exists()


def test_the_learned_base_rides_along_unless_the_draw_holds_that_effect(tmp_path):
    learned_file(tmp_path)
    doc = {**UNEXPLAINED, "learned": {"file": "fit.npz", "base": "latency:latency_s=0.2;noise:sigma_m=0.03"}}
    draws = robust.diagnosis_draws(doc, 3, 4, base=tmp_path)
    lib = robust.diagnosis_draws({**doc, "model_used": "library"}, 3, 4)
    for c, plain in zip(draws, lib):
        # the fitted noise is drawn (not the base's 0.03); the base's latency, fixed, and the learned effect added
        assert c[:1] == plain and c[1] == fx.CommandLatency(latency_s=0.2) and isinstance(c[2], fx.Learned)
        assert len(c) == 3


def test_without_a_learned_fit_the_draws_are_those_of_the_library_part(tmp_path):
    learned_file(tmp_path)
    lib = {k: v for k, v in UNEXPLAINED.items() if k not in ("learned", "model_used")}
    # a learned section that was not adopted (model_used library) is not drawn either
    unused = {**UNEXPLAINED, "model_used": "library"}
    a = robust.diagnosis_draws(lib, 6, 7)
    b = robust.diagnosis_draws(unused, 6, 7, base=tmp_path)
    assert a == b and not any(isinstance(e, fx.Learned) for c in a for e in c)
    assert robust.to_json(robust.ConfigurationSet("x", tuple(a), ("diagnosis",) * 6)) == \
        robust.to_json(robust.ConfigurationSet("x", tuple(b), ("diagnosis",) * 6))


def test_missing_unnamed_or_bad_learned_files_are_one_line_usage_errors(tmp_path):
    path = _write(tmp_path, UNEXPLAINED)
    with pytest.raises(UsageError, match="learned file .*fit.npz does not exist"):
        robust.parse(str(path), seed=0)
    _write(tmp_path, {**UNEXPLAINED, "learned": {"file": None}}, "nofile.json")
    with pytest.raises(UsageError, match="names no file"):
        robust.parse(str(tmp_path / "nofile.json"), seed=0)
    (tmp_path / "fit.npz").write_text("not a zip")
    with pytest.raises(UsageError, match="not a learned effect file") as err:
        robust.parse(str(path), seed=0)
    assert "\n" not in str(err.value)
    with pytest.raises(UsageError, match="unreadable|not found"):
        robust.from_json("x", [[{"effect": "learned", "file": str(tmp_path / "gone.npz")}]])


def test_identical_draws_share_one_simulator_and_give_the_hand_aggregated_fitness(tmp_path):
    fit = learned_file(tmp_path)
    only = {"verdict": "unexplained", "spec": "none", "effects": [], "model_used": "learned",
            "learned": {"file": str(fit)}}
    cs = robust.parse(str(_write(tmp_path, only)) + ":3", seed=1)
    assert len(set(cs.configurations)) == 1                   # nothing to draw: three copies of the learned effect
    mixed = robust.ConfigurationSet("m", cs.configurations[:2] + ((fx.CommandLatency(latency_s=0.4),),), ("x",) * 3)
    pop = Population.from_sexprs(PROGRAMS)
    for poses in ("shared", "all"):
        rf = robust.RobustFitness(mixed, "mean", "corridor", cases=1, robot=SHORT, seed=2, threads=1, poses=poses)
        assert rf.simulators[0] is rf.simulators[1] and rf.simulators[2] is not rf.simulators[0]
        got = rf(pop, 0)
        per = [Simulator("corridor", cases=s.starts, robot=SHORT, seed=2, threads=1, memo=False,
                         effects=c).evaluate_cases(pop) for s, c in zip(rf.simulators, mixed.configurations)]
        assert np.array_equal(got.raw, robust.aggregate(np.stack([p.raw for p in per]), "mean"))
    # the learned effect acts: without it the same programs score otherwise
    nominal = Simulator("corridor", cases=rf.simulators[0].starts, robot=SHORT, seed=2, threads=1).evaluate_cases(pop)
    assert not np.array_equal(per[0].raw, nominal.raw)


def test_evolution_with_learned_draws_runs_and_one_seed_fixes_it(tmp_path):
    learned_file(tmp_path)
    cs = robust.parse(str(_write(tmp_path, UNEXPLAINED)) + ":2", seed=3)
    cfg = GPConfig(population=8, generations=2, fitness_cases=1)

    def once():
        fit = robust.RobustFitness(cs, "q0.25", "corridor", cases=1, robot=SHORT, seed=3, threads=1, poses="all")
        return run(cfg, fit, seed=3)
    a, b = once(), once()
    assert a.best_program == b.best_program and a.best_raw == b.best_raw


def test_tiny_experiment_carries_the_learned_fit_into_the_diagnosis_draws(tmp_path, monkeypatch):
    fit = learned_file(tmp_path / "src")
    canned = {**{k: v for k, v in UNEXPLAINED.items() if k != "learned"},
              "learned_npz": base64.b64encode(fit.read_bytes()).decode("ascii"), "learned_base": "latency:latency_s=0.2",
              "seconds": 0.0}
    rt, doc, tasks = run_tiny_experiment(tmp_path, monkeypatch, "--realities", "g0-single", "--cache",
                                         str(tmp_path / "cache"), diagnosis=canned)
    kept = tmp_path / "cache" / f"learned_{__import__('hashlib').sha256(fit.read_bytes()).hexdigest()[:16]}.npz"
    assert kept.read_bytes() == fit.read_bytes()               # kept in the cache, named by its content
    assert [r["key"] for r in doc["realities"]] == ["g0-single"]
    d = doc["realities"][0]["diagnosis"]
    assert d["learned"]["file"] == str(kept.resolve()) and "learned_npz" not in d
    confs = tasks["robust-diagnosis"]["configurations"]
    assert len(confs) == 2 and all(c[-1] == {"effect": "learned", "file": str(kept.resolve())} for c in confs)
    assert all(c[0]["effect"] == "noise" and c[1] == {"effect": "latency", "latency_s": 0.2} for c in confs)
    assert d["learned"]["base"] == "latency:latency_s=0.2"
    assert tasks["corrected"]["sim_spec"] == UNEXPLAINED["spec"]      # the corrected set: the library part only
    cell = doc["table"][-1]["cells"]["g0-single"]
    assert doc["table"][-1]["method"] == "robust-diagnosis" and 0 <= cell["survived"] <= cell["tests"] == 10
    # a diagnosis without a learned fit is passed through unchanged
    assert rt.keep_learned({"spec": "none"}, tmp_path / "cache") == {"spec": "none"}


def test_merge_of_a_run_with_itself_keeps_its_statistics_and_a_part_replaces_its_cells(tmp_path, monkeypatch):
    rt, doc, _ = run_tiny_experiment(tmp_path, monkeypatch, "--seeds", "2")
    same = rt.merge_runs(doc, doc)
    for k in ("table", "per_reality", "across_realities"):
        assert same[k] == json.loads(json.dumps(doc[k]))
    part = json.loads(json.dumps(doc))
    row = next(r for r in part["table"] if r["method"] == "robust-diagnosis")
    part["table"] = [row]
    row["cells"] = {"f0-single": rt.cell([[True] * 10, [True] * 9 + [False]])}
    out = rt.merge_runs(doc, part)
    by = {r["method"]: r for r in out["table"]}
    assert by["robust-diagnosis"]["cells"]["f0-single"]["per_run_survived"] == [10, 9]
    old = next(r for r in doc["table"] if r["method"] == "robust-diagnosis")
    assert by["robust-diagnosis"]["cells"]["g0-single"] == old["cells"]["g0-single"]
    assert by["nominal"] == next(r for r in doc["table"] if r["method"] == "nominal")
    rep = out["replaced"]["robust-diagnosis|f0-single"]
    assert rep["old"] == old["cells"]["f0-single"] and 0 <= rep["paired_p_new_vs_old"] <= 1
    assert out["pairs"]["robust-diagnosis"]["pairs"] == 4
    assert "new vs old" in rt.merge_markdown(out)
    part["settings"] = {**part["settings"], "gp_seeds": [999]}        # not one of BASE's seeds
    with pytest.raises(SystemExit, match="some of BASE"):
        rt.merge_runs(doc, part)


def test_only_seeds_runs_a_share_into_the_cache_that_the_full_run_then_reuses(tmp_path, monkeypatch):
    import numba
    from _robust_util import CANNED_DIAGNOSIS, experiment
    rt = experiment()
    monkeypatch.setenv("NUMBA_NUM_THREADS", str(numba.config.NUMBA_NUM_THREADS))
    monkeypatch.setattr(rt, "diagnose_task", lambda t: dict(CANNED_DIAGNOSIS))
    monkeypatch.setattr(rt, "METHODS", rt.METHODS)     # --sets changes it: restored after the test
    ran = []
    real_task = rt.evolve_task
    monkeypatch.setattr(rt, "evolve_task", lambda t: (ran.append(t["gp_seed"]), real_task(t))[1])
    args = ["--tiny", "--out", str(tmp_path), "--workers", "1", "--seeds", "2", "--sets", "robust-diagnosis"]
    with pytest.raises(SystemExit) as bad:
        rt.main(args + ["--only-seeds", "999"])
    assert bad.value.code == 2
    assert rt.main(args + ["--only-seeds", "102"]) == 0
    part = json.loads((tmp_path / "robust_transfer_quick.json").read_text())
    assert set(ran) == {102} and part["settings"]["gp_seeds"] == [102]
    n102 = len(ran)
    assert rt.main(args) == 0                          # seed 102 from the cache, 101 run now
    assert ran.count(102) == n102 and ran.count(101) == n102
    full = json.loads((tmp_path / "robust_transfer_quick.json").read_text())
    # the share's cells are the full run's second run; merged into the full run on seed 102 they are its own
    for row, prow in zip(full["table"], part["table"]):
        for k, c in prow["cells"].items():
            assert c["per_run_survived"] == row["cells"][k]["per_run_survived"][1:]
    merged = rt.merge_runs(full, part)
    assert merged["settings"]["gp_seeds"] == [102]
    assert [r["cells"] for r in merged["table"]] == [r["cells"] for r in part["table"]]


def test_two_shares_on_disjoint_seeds_join_into_the_full_run(tmp_path, monkeypatch):
    from _robust_util import CANNED_DIAGNOSIS, experiment
    import numba
    rt = experiment()
    monkeypatch.setenv("NUMBA_NUM_THREADS", str(numba.config.NUMBA_NUM_THREADS))
    monkeypatch.setattr(rt, "diagnose_task", lambda t: dict(CANNED_DIAGNOSIS))
    monkeypatch.setattr(rt, "METHODS", rt.METHODS)
    args = ["--tiny", "--workers", "1", "--seeds", "2", "--sets", "robust-diagnosis", "--cache", str(tmp_path / "c")]
    docs = {}
    for name, extra in (("full", []), ("s102", ["--only-seeds", "102"]), ("s101", ["--only-seeds", "101"])):
        out = tmp_path / name
        assert rt.main(args + ["--out", str(out)] + extra) == 0
        docs[name] = json.loads((out / "robust_transfer_quick.json").read_text())
    joined = rt.join_parts([docs["s102"], docs["s101"]])        # either order: cells in seed order
    assert joined["settings"]["gp_seeds"] == [101, 102]
    robust_rows = [r for r in docs["full"]["table"] if r["method"] in rt.ROBUST]
    assert [r["cells"] for r in joined["table"]] == [r["cells"] for r in robust_rows]
    # the merge of BASE with the joined shares is BASE's own statistics
    assert rt.merge_runs(docs["full"], joined)["table"] == rt.merge_runs(docs["full"], docs["full"])["table"]
    with pytest.raises(SystemExit, match="disjoint"):
        rt.join_parts([docs["s101"], docs["s101"]])
    # the CLI: BASE and two PARTs, named by --stem
    assert rt.main(["--merge", str(tmp_path / "full" / "robust_transfer_quick.json"),
                    str(tmp_path / "s101" / "robust_transfer_quick.json"),
                    str(tmp_path / "s102" / "robust_transfer_quick.json"),
                    "--stem", "joined", "--out", str(tmp_path)]) == 0
    merged = json.loads((tmp_path / "joined.json").read_text())
    assert merged["settings"]["gp_seeds"] == [101, 102] and (tmp_path / "joined_table.md").exists()
    assert (tmp_path / "joined.png").stat().st_size > 0
