"""End to end (issue 9, item 7): logs written by the B21 bridge driving the emulated B21r, in
lockstep in this process (the path of ``gprobot run --port emulate://``), then diagnosed.

Without an effect the only gap may be the real timing difference between the base's sonar
schedule and the control loop, and it must then be named for what it is (a per-sonar lag read
from the logs), never an invented range noise; an effect the emulator carries is named."""
from pathlib import Path

import pytest

from gprobot.gap import diagnosis, recorder

PROGS = ["(IFLTE FR FL TL TR)", "(IFLTE FM MSD TL (IFLTE FR FL TL TR))"]
T = 30.0


@pytest.fixture(scope="module")
def tmp(tmp_path_factory):
    return tmp_path_factory.mktemp("gape2e")


def _timing_only(doc) -> bool:
    """Nothing is named, or only the sonar timing read from the logs."""
    if not doc["effects"]:
        return True
    form = (doc["parts"]["sensing"]["explanation"] or {}).get("form") or {}
    return {e["name"] for e in doc["effects"]} == {"ring"} and form.get("schedule") == "per-sonar lag read from the logs"


@pytest.mark.parametrize("tracker", [None, (0.005, 0.005)], ids=["odometry", "tracker"])
def test_bridge_logs_without_an_effect_show_only_the_timing(tmp, tracker):
    d = Path(tmp) / f"null_{'trk' if tracker else 'odo'}"
    recorder.record_bridge(PROGS, "none", 2, d, seed=1, tracker_sigma=tracker, time_limit_s=T)
    doc = diagnosis.diagnose([d]).doc
    assert doc["pose_source"] == ("tracker" if tracker else "odometry")
    assert doc["verdict"] in ("none", "identified"), doc["parts"]
    assert _timing_only(doc), doc["effects"]
    assert doc["where"]["decision"]["mismatches"] == 0
    assert doc["parts"]["motion"]["status"] != "unexplained"
    assert not doc["where"]["timing"]["differs"]          # the bridge's loop keeps the 0.1 s period


def test_bridge_logs_with_an_emulated_effect_name_it(tmp):
    d = Path(tmp) / "latency"
    recorder.record_bridge(PROGS, "latency:latency_s=0.5", 2, d, seed=1, tracker_sigma=None, time_limit_s=T)
    doc = diagnosis.diagnose([d]).doc
    assert doc["verdict"] != "unexplained", doc["parts"]
    lat = doc["effects"][0]                               # the first in the one ranking is THE cause
    assert lat["name"] == "latency" and lat["rank"] == 1, doc["effects"]
    assert abs(lat["values"]["latency_s"] - 0.5) <= max(0.05, 2 * lat["uncertainty"]["latency_s"])
    assert "noise" not in {e["name"] for e in doc["effects"]}    # the sonar timing is not range noise
