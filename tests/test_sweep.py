"""``gprobot sweep``: one run directory per grid point, a results table, the same runs as
``gprobot evolve``, a rerun that skips finished points, one-line errors for bad grids.

One local Dask cluster (two worker processes, loopback only) serves the module.
"""
from __future__ import annotations

import csv
import json
import socket

import pytest

from gprobot import cli, runner
from gprobot.commands.sweep import int_list
from gprobot.errors import UsageError


@pytest.fixture(scope="module")
def address():
    with runner.connect(workers=2, quiet=True) as c:
        yield c.scheduler.address


SMALL = ["--population", "8", "--generations", "2", "--no-progress"]


def _table(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_sweep_writes_a_run_directory_per_point_and_a_table(address, tmp_path, capsys):
    out = tmp_path / "sweep"
    rc = cli.main(["sweep", "--seeds", "1,2", "--fitness-cases", "1,2", *SMALL, "--out", str(out),
                   "--scheduler", address])
    assert rc == 0
    rows = _table(out / "results.csv")
    assert [(r["fitness_cases"], r["seed"]) for r in rows] == [("1", "1"), ("1", "2"), ("2", "1"), ("2", "2")]
    for r in rows:
        run_dir = out / r["point"]
        assert {p.name for p in run_dir.iterdir()} >= {"stats.jsonl", "best.sexpr", "checkpoint.npz", "result.json"}
        stats = [json.loads(line) for line in (run_dir / "stats.jsonl").read_text().splitlines()]
        assert len(stats) == 2 and r["population"] == "8" and r["env"] == "corridor"
        assert float(r["best_raw"]) == min(s["best_raw"] for s in stats)
        survival = [float(x) for x in r["survival_s"].split(";")]
        assert len(survival) == int(r["fitness_cases"]) and all(0 <= s <= 300 for s in survival)
        assert (r["success"] == "True") == all(s == 300 for s in survival)
        assert r["success_strict"] != "True" or r["success"] == "True"
    lines = (out / "results.jsonl").read_text().splitlines()
    assert [json.loads(x)["point"] for x in lines] == [r["point"] for r in rows]

    # the same run as 'gprobot evolve' with these settings, bit for bit
    evo = tmp_path / "evolve"
    assert cli.main(["evolve", "--seed", "2", "--fitness-cases", "2", "--population", "8", "--generations", "2",
                     "--threads", "1", "--no-progress", "--out", str(evo)]) == 0
    point = out / rows[3]["point"]
    for f in ("stats.jsonl", "best.sexpr"):
        assert (point / f).read_text() == (evo / f).read_text()

    # a rerun finds every point done and needs no cluster (nobody answers at this address)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        nobody = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    capsys.readouterr()
    assert cli.main(["sweep", "--seeds", "1,2", "--fitness-cases", "1,2", *SMALL, "--out", str(out),
                     "--scheduler", nobody]) == 0
    assert "(4 already done)" in capsys.readouterr().err
    assert _table(out / "results.csv") == rows


@pytest.mark.parametrize("option, value, named", [
    ("--seeds", "1,x", "'x'"),
    ("--seeds", "5-2", "'5-2'"),
    ("--fitness", "sqrt,squared", "'squared'"),
    ("--env", "corridor,nowhere", "nowhere"),
    ("--effects", "none|bogus:x=1", "bogus"),
    ("--fitness-cases", "2,9", "9"),
    ("--population", "0", "--population"),
])
def test_a_bad_grid_is_one_line_naming_it_and_exit_2(tmp_path, capsys, option, value, named):
    rc = cli.main(["sweep", option, value, "--out", str(tmp_path / "x"), "--scheduler", "inline"])
    err = capsys.readouterr().err
    assert rc == 2
    first = err.splitlines()[0]
    assert first.startswith("gprobot: error:") and named in first
    assert not (tmp_path / "x").exists()                   # nothing ran, nothing written


def test_int_lists_take_ranges_and_drop_duplicates():
    assert int_list("1,2,5-7,2", "--seeds", 0) == [1, 2, 5, 6, 7]
    with pytest.raises(UsageError, match="--seeds: '-1'"):
        int_list("-1", "--seeds", 0)


def test_sweep_help_lists_the_grid_options(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["sweep", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for opt in ("--seeds", "--env", "--fitness-cases", "--fitness", "--effects", "--population",
                "--generations", "--scheduler", "--workers"):
        assert opt in text
