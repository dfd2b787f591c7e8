"""Checkpoints: resume equals an uninterrupted run; bad files are refused untouched; writes are atomic."""
from __future__ import annotations

import io
import json
import os

import numpy as np
import pytest

from gprobot import checkpoint as ckpt
from gprobot import evolve, tree
from gprobot.config import GPConfig
from gprobot.errors import UsageError
from synthetic_fitness import synthetic_fitness

CFG = GPConfig(population=20, generations=6, tournament_size=4, init_max_depth=4)
SEED = 21
SETTINGS = {"env": "corridor", "cases": 3}


class Crash(Exception):
    pass


def crashing_at(k):
    def fitness(pop, g):
        if g == k:
            raise Crash(f"killed at generation {g}")
        return synthetic_fitness(pop, g)
    return fitness


def never_called(pop, g):
    raise AssertionError("a finished run must not evaluate again")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    res = evolve.run(CFG, synthetic_fitness, SEED, out, settings=SETTINGS)
    return res, out


def same_records(a, b):
    for name in ("stats.jsonl", "best.sexpr"):
        assert (a / name).read_text() == (b / name).read_text(), name


def snapshot(d):
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


@pytest.mark.parametrize("k", [1, 3, 5])
def test_resume_after_a_crash_equals_uninterrupted_run(reference, tmp_path, k):
    ref, ref_dir = reference
    with pytest.raises(Crash):
        evolve.run(CFG, crashing_at(k), SEED, tmp_path, settings=SETTINGS)
    assert ckpt.load(tmp_path / ckpt.FILENAME).generation == k - 1
    res = evolve.run(CFG, synthetic_fitness, SEED, tmp_path, resume=True)      # settings from the checkpoint
    assert res.history == ref.history
    assert (res.best_program, res.best_raw, res.best_generation) == (ref.best_program, ref.best_raw, ref.best_generation)
    assert not res.already_finished
    same_records(tmp_path, ref_dir)
    assert ckpt.load(tmp_path / ckpt.FILENAME).settings == SETTINGS


def test_crash_before_the_first_checkpoint_leaves_nothing_to_resume(tmp_path):
    with pytest.raises(Crash):
        evolve.run(CFG, crashing_at(0), SEED, tmp_path)
    with pytest.raises(UsageError, match="no checkpoint"):
        evolve.run(CFG, synthetic_fitness, SEED, tmp_path, resume=True)


def test_crash_between_checkpoint_and_records_is_repaired(reference, tmp_path, monkeypatch):
    ref, ref_dir = reference
    calls = {"n": 0}
    real = evolve._write_records

    def flaky(*args):
        calls["n"] += 1
        if calls["n"] == 3:
            raise Crash("killed after the checkpoint of generation 2")
        real(*args)

    monkeypatch.setattr(evolve, "_write_records", flaky)
    with pytest.raises(Crash):
        evolve.run(CFG, synthetic_fitness, SEED, tmp_path, settings=SETTINGS)
    monkeypatch.setattr(evolve, "_write_records", real)
    assert len((tmp_path / "stats.jsonl").read_text().splitlines()) == 2     # records lag the checkpoint
    res = evolve.run(CFG, synthetic_fitness, SEED, tmp_path, resume=True)
    assert res.history == ref.history
    same_records(tmp_path, ref_dir)


def test_finished_run_is_reported_and_can_be_extended(reference, tmp_path):
    ref, ref_dir = reference
    short = GPConfig(**{**ckpt.to_dict(CFG), "generations": 4})
    evolve.run(short, synthetic_fitness, SEED, tmp_path, settings=SETTINGS)
    again = evolve.run(short, never_called, SEED, tmp_path, resume=True)
    assert again.already_finished and again.generations == 4
    assert again.history == ref.history[:4]
    longer = evolve.run(CFG, synthetic_fitness, SEED, tmp_path, resume=True)   # 4 -> 6 generations
    assert longer.history == ref.history and longer.best_program == ref.best_program
    same_records(tmp_path, ref_dir)
    with pytest.raises(UsageError, match="already evaluated 6"):
        evolve.run(short, never_called, SEED, tmp_path, resume=True)


def test_checkpoint_round_trip(reference):
    ref, ref_dir = reference
    state = ckpt.load(ref_dir / ckpt.FILENAME)
    assert state.generation == CFG.generations - 1 and state.config == CFG and state.seed == SEED
    assert state.history == ref.history and state.settings == SETTINGS
    assert tree.population_of([state.best_codes]).sexpr(0) == ref.best_program
    assert len(state.population) == CFG.population and state.raw.shape == (CFG.population,)
    assert ckpt.dumps(state) == (ref_dir / ckpt.FILENAME).read_bytes()      # deterministic bytes
    assert (ref_dir / "best.sexpr").read_text() == ref.best_program + "\n"
    lines = [json.loads(x) for x in (ref_dir / "stats.jsonl").read_text().splitlines()]
    assert lines == list(ref.history)


# --- refusals --------------------------------------------------------------------------
def rewrite_meta(data: bytes, **changes) -> bytes:
    """A copy of a checkpoint with metadata changed and a *valid* digest (a well-formed foreign file)."""
    with np.load(io.BytesIO(data)) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays["meta"].tobytes())
    meta.update(changes)
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    arrays["sha256"] = ckpt._digest(arrays)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def edit_array(data: bytes, name: str) -> bytes:
    """A copy with one array changed but the old digest kept (a hand-edited file)."""
    with np.load(io.BytesIO(data)) as z:
        arrays = {k: z[k] for k in z.files}
    arrays[name] = arrays[name] * 0.5
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def other_npz() -> bytes:
    buf = io.BytesIO()
    np.savez(buf, weights=np.arange(10.0))
    return buf.getvalue()


def flip_byte(data: bytes, where: float) -> bytes:
    b = bytearray(data)
    b[int(len(b) * where)] ^= 0xFF
    return bytes(b)


BAD = {
    "random bytes": (lambda good: np.random.default_rng(0).bytes(3000), "not an .npz"),
    "empty file": (lambda good: b"", "not an .npz"),
    "edited contents": (lambda good: edit_array(good, "raw"), "digest"),
    "truncated": (lambda good: good[:len(good) // 2], "cannot read"),
    "another npz": (lambda good: other_npz(), "missing"),
    "a flipped byte": (lambda good: flip_byte(good, 0.3), ""),
    "wrong tag": (lambda good: rewrite_meta(good, format="deap-logbook"), "format tag"),
    "wrong version": (lambda good: rewrite_meta(good, version=99), "version 99"),
    "bad config": (lambda good: rewrite_meta(good, config={"population": 20, "colour": "red"}), "inconsistent"),
}


@pytest.mark.parametrize("kind", sorted(BAD))
def test_corrupt_or_foreign_checkpoint_is_refused_untouched(reference, tmp_path, kind):
    ref, ref_dir = reference
    make, words = BAD[kind]
    for name, data in snapshot(ref_dir).items():
        (tmp_path / name).write_bytes(data)
    bad = make((ref_dir / ckpt.FILENAME).read_bytes())
    (tmp_path / ckpt.FILENAME).write_bytes(bad)
    before = snapshot(tmp_path)
    with pytest.raises(UsageError, match="not a usable gprobot checkpoint") as info:
        ckpt.load(tmp_path / ckpt.FILENAME)
    assert words in str(info.value)
    assert str(tmp_path / ckpt.FILENAME) in str(info.value)
    with pytest.raises(UsageError):
        evolve.run(CFG, never_called, SEED, tmp_path, resume=True)
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("change, words", [
    ({"population": 21}, "population"),
    ({"tournament_size": 7}, "tournament_size"),
    ({"p_crossover": 0.9, "p_reproduction": 0.1, "p_mutation": 0.0}, "p_crossover"),
])
def test_resume_with_a_mismatched_config_is_refused(reference, tmp_path, change, words):
    ref, ref_dir = reference
    for name, data in snapshot(ref_dir).items():
        (tmp_path / name).write_bytes(data)
    before = snapshot(tmp_path)
    other = GPConfig(**{**ckpt.to_dict(CFG), **change})
    with pytest.raises(UsageError, match=words):
        evolve.run(other, never_called, SEED, tmp_path, resume=True)
    with pytest.raises(UsageError, match="seed"):
        evolve.run(CFG, never_called, SEED + 1, tmp_path, resume=True)
    with pytest.raises(UsageError, match="settings"):
        evolve.run(CFG, never_called, SEED, tmp_path, resume=True, settings={"env": "other"})
    assert snapshot(tmp_path) == before


def test_a_new_run_never_overwrites_an_old_one(reference, tmp_path):
    ref, ref_dir = reference
    for name, data in snapshot(ref_dir).items():
        (tmp_path / name).write_bytes(data)
    before = snapshot(tmp_path)
    with pytest.raises(UsageError, match="already holds a run"):
        evolve.run(CFG, never_called, SEED, tmp_path)
    assert snapshot(tmp_path) == before


# --- atomic writes ----------------------------------------------------------------------
def test_crash_during_a_checkpoint_write_leaves_the_previous_one(reference, tmp_path, monkeypatch):
    ref, ref_dir = reference
    real = os.replace
    calls = {"n": 0}

    def failing_replace(src, dst):
        calls["n"] += 1
        if calls["n"] == 7:              # 3 writes per generation: this is generation 2's checkpoint
            raise OSError("power cut")
        return real(src, dst)

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="power cut"):
        evolve.run(CFG, synthetic_fitness, SEED, tmp_path, settings=SETTINGS)
    monkeypatch.setattr(os, "replace", real)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best.sexpr", ckpt.FILENAME, "stats.jsonl"]  # no temp left
    assert ckpt.load(tmp_path / ckpt.FILENAME).generation == 1
    res = evolve.run(CFG, synthetic_fitness, SEED, tmp_path, resume=True)
    assert res.history == ref.history
    same_records(tmp_path, ref_dir)


def test_atomic_write_replaces_whole_files(tmp_path, monkeypatch):
    target = tmp_path / "f.txt"
    ckpt.atomic_write_text(target, "old\n")
    monkeypatch.setattr(os, "replace", lambda s, d: (_ for _ in ()).throw(OSError("no")))
    with pytest.raises(OSError):
        ckpt.atomic_write_text(target, "new\n" * 1000)
    assert target.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == ["f.txt"]
