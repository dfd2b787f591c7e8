"""Run log format v1 (docs/runlog.md): writer and reader."""
from __future__ import annotations

import json
import numpy as np
import pytest

from gprobot import config
from gprobot.errors import UsageError
from gprobot.runlog import (RunLogWriter, make_header, read_runlog, read_runlogs)

ROBOT = config.RobotConfig()
MAX = ROBOT.sonar_limit_m


def header(case=0, sources=("odometry",)):
    return make_header("(IFLTE FR FL TL TR)", "corridor", "envs/corridor.json", "ab" * 32, case,
                       [0.78, 0.60, 1.5708], ROBOT, "emulator", list(sources),
                       created="2026-12-12T10:00:00Z")


def write_case(path, n=5, sources=("odometry",), end=True):
    rng = np.random.default_rng(1)
    sonars = rng.uniform(0.3, 4.0, size=(n, 24))
    sonars[:, 3] = MAX                    # no echo -> null
    with RunLogWriter(path, header(sources=sources)) as log:
        for k in range(n):
            log.step(0.1 * k, sonars[k], k == n - 1, ROBOT.turn_rate_rps * (k % 3 - 1), 0.1,
                     odometry=[0.78 + 0.01 * k, 0.6, 1.57] if k != 2 else None,
                     tracker=[1.0, 2.0, 3.0] if "tracker" in sources else None)
        if end:
            log.end(0.1 * n, "bump", 0.1 * n, sonar=sonars[-1], detail="bumper 0x41")
    return sonars


def test_header_has_the_robot_block():
    h = header()
    assert h["format"] == "gprobot-runlog" and h["version"] == 1
    assert h["robot"]["sonar_max_m"] == pytest.approx(5.267)
    assert h["robot"]["sonar_min_m"] == pytest.approx(0.267)
    assert len(h["robot"]["sonar_bearings_rad"]) == 24
    assert h["robot"]["sonar_bearings_rad"][11] == pytest.approx(np.deg2rad(7.5))
    assert h["control_period_s"] == 0.1 and h["time_limit_s"] == 300.0


def test_round_trip(tmp_path):
    p = tmp_path / "case0.jsonl"
    sonars = write_case(p)
    log = read_runlog(p)
    assert log.complete and log.warnings == ()
    assert log.n == 5
    np.testing.assert_allclose(log.t, 0.1 * np.arange(5), atol=1e-9)
    np.testing.assert_allclose(log.sonar, np.where(np.arange(24) == 3, MAX, sonars), atol=1e-6)
    assert log.sonar_null[:, 3].all() and log.sonar_null.sum() == 5
    assert log.bump.tolist() == [False, False, False, False, True]
    assert log.cmd_turn[0] == -ROBOT.turn_rate_rps        # exact, not rounded
    assert np.isnan(log.odometry[2]).all() and log.odometry[3, 0] == pytest.approx(0.81)
    assert log.tracker is None                             # not in pose_sources
    assert log.end["reason"] == "bump" and log.end["detail"] == "bumper 0x41"
    assert log.survival_s == pytest.approx(0.5)
    assert log.controller == "(IFLTE FR FL TL TR)" and log.case == 0 and log.source == "emulator"
    assert log.environment["name"] == "corridor"
    np.testing.assert_allclose(log.start_pose, [0.78, 0.60, 1.5708])


def test_every_line_is_on_disk_before_close(tmp_path):
    p = tmp_path / "live.jsonl"
    w = RunLogWriter(p, header())
    w.step(0.0, [1.0] * 24, False, 0.0, 0.1, odometry=[0, 0, 0])
    # another reader sees the step while the writer is still open (flushed per line)
    log = read_runlog(p)
    assert log.n == 1 and not log.complete and log.end["reason"] == "incomplete"
    w.close()
    w.close()  # idempotent


def test_truncated_last_line_keeps_complete_steps(tmp_path):
    p = tmp_path / "cut.jsonl"
    write_case(p, n=6, end=False)
    data = p.read_bytes()
    p.write_bytes(data[:-40])           # cut the last step line in the middle
    log = read_runlog(p)
    assert not log.complete
    assert log.n == 5
    assert log.end["reason"] == "incomplete"
    assert log.end["survival_s"] == pytest.approx(0.4)
    assert any("truncated" in w for w in log.warnings)


def test_missing_end_line_is_incomplete(tmp_path):
    p = tmp_path / "noend.jsonl"
    write_case(p, n=3, end=False)
    log = read_runlog(p)
    assert not log.complete and log.n == 3 and log.end["reason"] == "incomplete"
    assert any("no end line" in w for w in log.warnings)


def rewrite_line(path, index, edit):
    """Replace line ``index`` (0 = the header) of a log by ``edit(line)``."""
    lines = path.read_text().splitlines()
    lines[index] = edit(lines[index])
    path.write_text("\n".join(lines) + "\n")


def test_garbage_line_names_file_and_line(tmp_path):
    p = tmp_path / "bad.jsonl"
    write_case(p, n=4)
    rewrite_line(p, 2, lambda line: "this is not json")
    with pytest.raises(UsageError, match=r"bad\.jsonl:3"):
        read_runlog(p)


def test_bad_step_values_are_errors(tmp_path):
    p = tmp_path / "badstep.jsonl"
    write_case(p, n=3)

    def short_sonar(line):
        obj = json.loads(line)
        obj["sonar"] = obj["sonar"][:23]
        return json.dumps(obj)
    rewrite_line(p, 1, short_sonar)
    with pytest.raises(UsageError, match=r"badstep\.jsonl:2.*sonar"):
        read_runlog(p)


def test_line_after_end_is_an_error(tmp_path):
    p = tmp_path / "after.jsonl"
    write_case(p, n=2)
    with open(p, "a") as f:
        f.write(json.dumps({"t": 9.0, "sonar": [1.0] * 24, "bump": False,
                            "cmd_turn": 0.0, "cmd_speed": 0.1}) + "\n")
    with pytest.raises(UsageError, match=r"after\.jsonl:5.*after the end"):
        read_runlog(p)


def test_unknown_keys_are_ignored(tmp_path):
    p = tmp_path / "extra.jsonl"
    h = header()
    h["future_field"] = {"x": 1}
    with RunLogWriter(p, h) as log:
        log.step(0.0, [2.0] * 24, False, 0.0, 0.1, odometry=[0, 0, 0], nodes=17, battery_v=24.1)
        log.end(0.1, "time_limit", 0.1, guard_latency_s=0.01)
    lines = p.read_text().splitlines()
    assert json.loads(lines[1])["nodes"] == 17
    r = read_runlog(p)
    assert r.complete and r.n == 1 and r.header["future_field"] == {"x": 1}
    assert r.end["guard_latency_s"] == 0.01


def test_null_sonar_reads_as_max(tmp_path):
    p = tmp_path / "null.jsonl"
    with RunLogWriter(p, header()) as log:
        log.step(0.0, [None] + [float("nan")] + [1.5] * 22, False, 0.0, 0.1)
        log.end(0.1, "operator", 0.1)
    raw = json.loads(p.read_text().splitlines()[1])
    assert raw["sonar"][:3] == [None, None, 1.5]
    r = read_runlog(p)
    assert r.sonar[0, 0] == MAX and r.sonar[0, 1] == MAX and r.sonar[0, 2] == 1.5
    assert r.sonar_null[0].tolist()[:3] == [True, True, False]
    assert np.isnan(r.odometry).all()


def test_tracker_source(tmp_path):
    p = tmp_path / "trk.jsonl"
    write_case(p, n=3, sources=("odometry", "tracker"))
    r = read_runlog(p)
    np.testing.assert_allclose(r.tracker, [[1, 2, 3]] * 3)


def test_refuses_to_overwrite(tmp_path):
    p = tmp_path / "x.jsonl"
    write_case(p, n=1)
    before = p.read_bytes()
    with pytest.raises(UsageError, match="already exists"):
        RunLogWriter(p, header())
    assert p.read_bytes() == before


def test_unwritable_directory():
    # /proc refuses new files even to root, so this holds whoever runs the tests
    with pytest.raises(UsageError, match="cannot write"):
        RunLogWriter("/proc/gprobot-no-such-dir/a.jsonl", header())


def test_directory_path_where_a_file_is(tmp_path):
    f = tmp_path / "file"
    f.write_text("")
    with pytest.raises(UsageError, match="cannot write"):
        RunLogWriter(f / "a.jsonl", header())


def test_writer_rejects_bad_reason_and_step_after_end(tmp_path):
    with RunLogWriter(tmp_path / "r.jsonl", header()) as log:
        with pytest.raises(ValueError):
            log.end(0.0, "incomplete", 0.0)
        log.end(0.0, "error", 0.0)
        with pytest.raises(ValueError):
            log.step(0.1, [1.0] * 24, False, 0.0, 0.1)


def test_bad_header_is_an_error(tmp_path):
    p = tmp_path / "h.jsonl"
    p.write_text(json.dumps({"format": "gprobot-runlog", "version": 2}) + "\n")
    with pytest.raises(UsageError, match=r"h\.jsonl:1.*version"):
        read_runlog(p)
    (tmp_path / "e.jsonl").write_text("")
    with pytest.raises(UsageError, match="empty"):
        read_runlog(tmp_path / "e.jsonl")


def test_read_many_sorted(tmp_path):
    for name in ("b.jsonl", "a.jsonl", "sub/c.jsonl"):
        (tmp_path / name).parent.mkdir(exist_ok=True)
        write_case(tmp_path / name, n=2)
    logs = read_runlogs([tmp_path, tmp_path / "a.jsonl"])
    assert [log.path.name for log in logs] == ["a.jsonl", "b.jsonl", "c.jsonl"]
    with pytest.raises(UsageError):
        read_runlogs([tmp_path / "nope"])
