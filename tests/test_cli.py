"""The command line as a user drives it: tiny settings, real files, exit codes."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gprobot import cli

COMMANDS = sorted(cli._available())


def run_cli(*args):
    return cli.main([str(a) for a in args])


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        run_cli(command, "--help")
    assert exc.value.code == 0
    assert "usage: gprobot " + command in capsys.readouterr().out


def test_unknown_command_suggests_the_close_one(capsys):
    assert run_cli("evolv") == 2
    assert "did you mean 'evolve'" in capsys.readouterr().err


def test_eval_text_json_and_plot(tmp_path, capsys):
    png = tmp_path / "paths.png"
    assert run_cli("eval", "(IFLTE FR FL TL TR)", "--plot", png) == 0
    out = capsys.readouterr().out
    assert "successful: yes" in out and "time_limit" in out
    assert png.stat().st_size > 1000
    assert run_cli("eval", "RHALT", "--json", "--fitness-cases", "2") == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["schema"] == 1 and doc["program"] == "RHALT"
    assert len(doc["cases"]) == 2 and not doc["successful"]
    assert all(c["reason"] == "sonar_abort" for c in doc["cases"])
    assert doc["raw_fitness"] == pytest.approx(sum(c["raw"] for c in doc["cases"]) / 2)


def test_eval_reads_a_program_file(tmp_path, capsys):
    f = tmp_path / "best.sexpr"
    f.write_text("(IFLTE FR FL TL TR)\n")
    assert run_cli("eval", f, "--json") == 0
    assert json.loads(capsys.readouterr().out)["successful"]


@pytest.mark.parametrize("program, message", [
    ("(IFLTE FR FL TL", "missing ')' at position 0"),
    ("(IFLTE FR FOO TL TR)", "unknown symbol at position 10 ('FOO')"),
    ("(PROGN2 FR)", "PROGN2 takes 2 arguments, got 1"),
    ("no_such_file.sexpr", "neither an s-expression nor a program file"),
])
def test_bad_programs_are_one_line_and_exit_2(program, message, capsys):
    assert run_cli("eval", program) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) <= 2


def test_bad_settings_exit_2(capsys):
    assert run_cli("eval", "TL", "--fitness-cases", "50") == 2
    assert "start poses" in capsys.readouterr().err
    assert run_cli("eval", "TL", "--env", "nowhere") == 2
    assert "no such environment" in capsys.readouterr().err
    assert run_cli("eval", "TL", "--effects", "gremlins:x=1") == 2
    assert "unknown effect" in capsys.readouterr().err


def test_evolve_writes_records_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["evolve", "--population", "12", "--generations", "2", "--seed", "3", "--out", out, "--no-progress"]
    assert run_cli(*args) == 0
    text = capsys.readouterr().out
    assert "best" in text and "records" in text
    lines = (out / "stats.jsonl").read_text().splitlines()
    assert len(lines) == 2
    best = (out / "best.sexpr").read_text().strip()
    assert json.loads(lines[-1])["best_so_far_raw"] == pytest.approx(
        min(json.loads(x)["best_raw"] for x in lines))
    assert best
    assert run_cli(*args) == 2
    assert "already holds a run" in capsys.readouterr().err


def test_resume_takes_no_other_settings(tmp_path, capsys):
    out = tmp_path / "run"
    assert run_cli("evolve", "--population", "8", "--generations", "1", "--out", out, "--no-progress") == 0
    capsys.readouterr()
    assert run_cli("evolve", "--resume", out, "--population", "9") == 2
    assert "do not also give --population" in capsys.readouterr().err
    assert run_cli("evolve", "--resume", out, "--env", "large") == 2
    assert "do not also give --env" in capsys.readouterr().err
    assert run_cli("evolve", "--resume", out, "--no-progress") == 0
    assert "already finished" in capsys.readouterr().out


def test_resume_refuses_a_corrupt_checkpoint_and_leaves_it(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "checkpoint.npz").write_bytes(b"not a checkpoint at all")
    assert run_cli("evolve", "--resume", out) == 2
    assert "checkpoint" in capsys.readouterr().err
    assert (out / "checkpoint.npz").read_bytes() == b"not a checkpoint at all"


def _evolve_cmd(out, *extra):
    return [sys.executable, "-m", "gprobot.cli", "evolve", "--population", "16", "--generations", "6",
            "--seed", "11", "--out", str(out), "--no-progress", *extra]


def test_a_killed_run_resumes_to_the_uninterrupted_result(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    whole = tmp_path / "whole"
    subprocess.run(_evolve_cmd(whole), check=True, env=env, capture_output=True, timeout=300)
    killed = tmp_path / "killed"
    proc = subprocess.Popen(_evolve_cmd(killed), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    stats = killed / "stats.jsonl"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        if stats.exists() and len(stats.read_text().splitlines()) >= 2:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.01)
    proc.wait(timeout=60)
    n_before = len(stats.read_text().splitlines())
    subprocess.run([sys.executable, "-m", "gprobot.cli", "evolve", "--resume", str(killed), "--no-progress"],
                   check=True, env=env, capture_output=True, timeout=300)
    assert (killed / "stats.jsonl").read_text() == (whole / "stats.jsonl").read_text()
    assert (killed / "best.sexpr").read_text() == (whole / "best.sexpr").read_text()
    # it really was killed mid-run: after two generations were recorded, before the sixth
    assert proc.returncode == -signal.SIGKILL and 2 <= n_before < 6


def test_robot_options_need_a_robot(tmp_path, capsys):
    assert run_cli("evolve", "--robot-time-limit", "5", "--out", tmp_path / "r") == 2
    assert "go with --robot" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
