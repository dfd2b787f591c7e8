"""Environment files: the shipped envs load and are what they claim; broken files are refused."""
from __future__ import annotations

import copy
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Point

from gprobot.errors import UsageError
from gprobot.sim import raycast as rc
from gprobot.sim.world import START_CLEARANCE_M, list_worlds, load_world

REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ the shipped envs

@pytest.mark.parametrize("name", ["corridor", "large"])
def test_env_loads_and_is_consistent(name):
    w = load_world(name)
    assert w.name == name
    assert w.path == (REPO / "envs" / f"{name}.json").resolve()
    assert w.free_space.is_valid and w.free_space.geom_type == "Polygon"
    assert w.segments.dtype == np.float64 and w.segments.flags.c_contiguous
    assert w.segments.shape[1] == 4 and w.n_segments > 10
    assert not w.segments.flags.writeable                       # frozen
    assert w.start_poses.shape[0] >= 3 and w.start_poses.shape[1] == 3
    # the segments are exactly the free space's rings
    rings = [w.free_space.exterior, *w.free_space.interiors]
    assert w.n_segments == sum(len(r.coords) - 1 for r in rings)
    total = np.hypot(w.segments[:, 2] - w.segments[:, 0], w.segments[:, 3] - w.segments[:, 1]).sum()
    assert total == pytest.approx(w.free_space.boundary.length, rel=1e-12)
    # every segment is binned in at least one cell, and every binned entry is a real segment
    assert set(np.unique(w.arrays.cell_items)) == set(range(w.n_segments))
    assert w.arrays.cell_start[-1] == len(w.arrays.cell_items) == len(w.arrays.cell_segs)
    assert 0.25 <= w.arrays.cell_m <= 1.5


@pytest.mark.parametrize("name", ["corridor", "large"])
def test_start_poses_have_clearance_and_differ(name):
    w = load_world(name)
    assert START_CLEARANCE_M == pytest.approx(0.267 + 0.40)
    for x, y, _ in w.start_poses:
        assert w.free_space.contains(Point(x, y))
        assert w.free_space.boundary.distance(Point(x, y)) >= START_CLEARANCE_M
        # the same from the ray caster's side: no wall within the clearance
        assert rc.nearest_wall_m(w.arrays, x, y, START_CLEARANCE_M) == math.inf
    first3 = w.start_poses[:3]
    for i in range(3):
        for j in range(i + 1, 3):
            assert np.hypot(*(first3[i, :2] - first3[j, :2])) > 1.0
            dth = abs((first3[i, 2] - first3[j, 2] + math.pi) % (2 * math.pi) - math.pi)
            assert dth > 0.2


def test_corridor_is_the_papers_lab():
    w = load_world("corridor")
    # 1.56 m wide: from the centre line the side walls are 0.78 m away
    assert rc.cast_ray(w.arrays, 3.0, 0.78, 0.0, 1.0, 5.0)[0] == pytest.approx(0.78)
    assert rc.cast_ray(w.arrays, 3.0, 0.78, 0.0, -1.0, 5.0)[0] == pytest.approx(0.78)
    # 6.29 m long: wall at x = 0, tube barrier's front at x = 6.29 on the centre line
    assert rc.cast_ray(w.arrays, 3.0, 0.78, -1.0, 0.0, 5.0)[0] == pytest.approx(3.0)
    assert rc.cast_ray(w.arrays, 3.0, 0.78, 1.0, 0.0, 5.0)[0] == pytest.approx(3.29)
    # the door recess in the upper wall near the left end: 0.30 m deeper there
    assert rc.cast_ray(w.arrays, 0.95, 0.78, 0.0, 1.0, 5.0)[0] == pytest.approx(1.08)
    # the barrier is scalloped (tubes), not flat: between two tubes it lies further back
    t_on = rc.cast_ray(w.arrays, 5.0, 0.78, 1.0, 0.0, 5.0)[0]
    t_between = rc.cast_ray(w.arrays, 5.0, 0.91, 1.0, 0.0, 5.0)[0]
    assert t_between > t_on + 0.05
    assert w.free_space.area == pytest.approx(1.56 * 6.29 + 0.9 * 0.3, rel=0.02)


def test_large_has_a_loop_and_thin_boards():
    w = load_world("large")
    assert len(w.free_space.interiors) >= 1                      # the loop around the block
    lengths = np.hypot(w.segments[:, 2] - w.segments[:, 0], w.segments[:, 3] - w.segments[:, 1])
    assert np.count_nonzero(lengths <= 0.031) >= 6                # 3 boards, 2 thin ends each
    xs = w.free_space.bounds
    assert 8.0 <= xs[2] - xs[0] <= 12.5 and 8.0 <= xs[3] - xs[1] <= 12.5


def test_list_worlds_and_lookup():
    names = list_worlds()
    assert "corridor" in names and "large" in names
    by_path = load_world(str(REPO / "envs" / "large.json"))
    assert by_path.name == "large"


def test_lookup_from_another_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert load_world("corridor").name == "corridor"
    # a ./envs/ of the working directory is searched too
    (tmp_path / "envs").mkdir()
    (tmp_path / "envs" / "mine.json").write_text(json.dumps(_valid_doc()))
    assert "mine" in list_worlds()
    w = load_world("mine")
    assert w.name == "box" and w.path == (tmp_path / "envs" / "mine.json").resolve()


def test_sha256_is_of_the_file_bytes_and_stable():
    w1, w2 = load_world("corridor"), load_world("corridor")
    digest = hashlib.sha256((REPO / "envs" / "corridor.json").read_bytes()).hexdigest()
    assert w1.sha256 == w2.sha256 == digest
    assert load_world("large").sha256 != digest


def test_obstacles_may_overlap_and_cross_the_outer_wall(tmp_path):
    doc = _valid_doc()
    doc["obstacles"] += [{"name": "a", "circle": [2.5, 4.5, 0.4]},
                         {"name": "b", "circle": [2.9, 4.5, 0.4], "sides": 8},
                         {"name": "c", "polygon": [[-1, 3.5], [1, 3.5], [1, 4.5], [-1, 4.5], [-1, 3.5]]}]
    w = load_world(_write(tmp_path, doc))
    assert len(w.free_space.interiors) == 2                      # a and b merge; the pillar
    assert len(w.free_space.exterior.coords) - 1 == 8            # c notches the outer wall
    assert rc.cast_ray(w.arrays, 2.7, 1.5, 0.0, 1.0, 9.0)[0] > 2.0    # a + b seen as one body


# ------------------------------------------------------------------ broken files

def _valid_doc():
    return {"format": "gprobot-env", "version": 1, "name": "box",
            "outer": [[0, 0], [6, 0], [6, 6], [0, 6], [0, 0]],
            "obstacles": [{"name": "pillar", "polygon": [[4, 4], [5, 4], [5, 5], [4, 5], [4, 4]]}],
            "start_poses": [[1.5, 1.5, 0.0]]}


def _write(tmp_path, doc, text=None, name="bad.json"):
    p = tmp_path / name
    p.write_text(text if text is not None else json.dumps(doc))
    return str(p)


def _refused(tmp_path, mutate=None, text=None, *words):
    doc = copy.deepcopy(_valid_doc())
    if mutate:
        mutate(doc)
    path = _write(tmp_path, doc, text)
    with pytest.raises(UsageError) as ei:
        load_world(path)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith(path + ": "), msg
    for w in words:
        assert w in msg, (w, msg)
    return msg


def test_bad_json(tmp_path):
    _refused(tmp_path, None, '{"format": "gprobot-env", "version": 1,,}', "bad JSON", "line 1")


def test_top_level_not_an_object(tmp_path):
    _refused(tmp_path, None, "[1, 2]", "top level", "JSON object")


def test_missing_key(tmp_path):
    _refused(tmp_path, lambda d: d.pop("start_poses"), None, "missing key", "start_poses")


def test_unknown_top_key(tmp_path):
    _refused(tmp_path, lambda d: d.update(startposes=[]), None, "unknown key", "startposes")


def test_unknown_obstacle_key(tmp_path):
    _refused(tmp_path, lambda d: d["obstacles"][0].update(colour="red"), None,
             "obstacle 0 'pillar'", "unknown key", "colour")


def test_wrong_format_and_version(tmp_path):
    _refused(tmp_path, lambda d: d.update(format="geojson"), None, "format", "geojson")
    _refused(tmp_path, lambda d: d.update(version=2), None, "version", "expected 1")


def test_non_finite_number(tmp_path):
    text = json.dumps(_valid_doc()).replace("[6, 6]", "[6, NaN]")
    _refused(tmp_path, None, text, "outer", "point 2", "finite")
    _refused(tmp_path, lambda d: d["start_poses"].__setitem__(0, [1.5, 1.5, float("inf")]), None,
             "start pose 0", "finite")


def test_ring_not_closed(tmp_path):
    _refused(tmp_path, lambda d: d["obstacles"][0]["polygon"].pop(), None,
             "obstacle 0 'pillar'", "not closed")


def test_fewer_than_three_points(tmp_path):
    _refused(tmp_path, lambda d: d["obstacles"][0].update(polygon=[[4, 4], [5, 5], [4, 4]]), None,
             "obstacle 0 'pillar'", "fewer than 3")


def test_self_intersecting(tmp_path):
    bowtie = [[3, 3], [5, 5], [5, 3], [3, 5], [3, 3]]
    _refused(tmp_path, lambda d: d["obstacles"][0].update(polygon=bowtie), None,
             "obstacle 0 'pillar'", "invalid polygon", "Self-intersection")
    _refused(tmp_path, lambda d: d.update(outer=[[0, 0], [6, 6], [6, 0], [0, 6], [0, 0]]), None,
             "outer", "Self-intersection")


def test_unnamed_obstacle_is_named_by_index(tmp_path):
    def m(d):
        d["obstacles"].append({"polygon": [[1, 1], [2, 2], [2, 1], [1, 2], [1, 1]]})
    _refused(tmp_path, m, None, "obstacle 1:", "Self-intersection")


def test_bad_circle(tmp_path):
    _refused(tmp_path, lambda d: d["obstacles"].append({"name": "tube", "circle": [3, 3, 0.0]}), None,
             "obstacle 1 'tube'", "radius")
    _refused(tmp_path, lambda d: d["obstacles"].append({"name": "tube", "circle": [3, 3, 0.2], "sides": 2}),
             None, "obstacle 1 'tube'", "sides")
    _refused(tmp_path, lambda d: d["obstacles"].append({"name": "both", "circle": [3, 3, 0.2],
                                                        "polygon": [[0, 0], [1, 0], [1, 1], [0, 0]]}),
             None, "obstacle 1 'both'", "exactly one")


def test_obstacle_outside_the_arena(tmp_path):
    far = [[10, 10], [11, 10], [11, 11], [10, 11], [10, 10]]
    _refused(tmp_path, lambda d: d["obstacles"].append({"name": "lost", "polygon": far}), None,
             "obstacle 1 'lost'", "entirely outside")


def test_free_space_not_connected(tmp_path):
    wall = [[-1, 2.9], [7, 2.9], [7, 3.1], [-1, 3.1], [-1, 2.9]]
    _refused(tmp_path, lambda d: d["obstacles"].append({"name": "wall", "polygon": wall}), None,
             "free space", "not one connected polygon", "2 pieces")


def test_start_pose_outside_free_space(tmp_path):
    _refused(tmp_path, lambda d: d["start_poses"].append([4.5, 4.5, 0.0]), None,
             "start pose 1", "outside the free space")
    _refused(tmp_path, lambda d: d["start_poses"].append([-2.0, 1.0, 0.0]), None,
             "start pose 1", "outside the free space")


def test_start_pose_too_close_to_a_wall(tmp_path):
    msg = _refused(tmp_path, lambda d: d["start_poses"].append([0.6, 3.0, 1.0]), None,
                   "start pose 1", "0.600 m from the nearest wall", "0.667")
    assert "abort" in msg
    _refused(tmp_path, lambda d: d["start_poses"].append([3.6, 3.6, 0.0]), None,   # near the pillar
             "start pose 1", "0.566 m from the nearest wall")


def test_empty_start_poses(tmp_path):
    _refused(tmp_path, lambda d: d.update(start_poses=[]), None, "start_poses", "non-empty")


def test_unknown_env_id(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(UsageError) as ei:
        load_world("nowhere")
    assert "nowhere" in str(ei.value) and "corridor" in str(ei.value)


def test_not_utf8(tmp_path):
    p = tmp_path / "bin.json"
    p.write_bytes(b"\xff\xfe\x00{")
    with pytest.raises(UsageError, match="bad JSON"):
        load_world(str(p))
