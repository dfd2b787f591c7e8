"""Checkpoints of a GP run, and atomic file writes.

A checkpoint is written after every evaluated generation and holds all that
the run needs to go on exactly as if it had never stopped: the evaluated
population and its raw fitness, the generator's bit-generator state, the
generation index, the history (one stats dict per generation), the best so
far, the config, the seed and the CLI's settings.

File format (``checkpoint.npz``; version 1; see ``docs/gp.md``): an
uncompressed NumPy ``.npz`` read with ``allow_pickle=False``, with arrays

* ``meta``: uint8, UTF-8 JSON: ``format`` ("gprobot-checkpoint"),
  ``version`` (1), ``generation``, ``rng_state``, ``history``, ``best_raw``,
  ``best_generation``, ``config``, ``seed``, ``settings``, ``numpy``;
* ``codes`` uint8, ``offsets`` int64: the population (as ``tree.Population``);
* ``raw`` float64: its raw fitness; ``best_codes`` uint8: the best program;
* ``sha256``: uint8, the SHA-256 of ``meta`` and the four arrays' bytes.

:func:`load` refuses anything else (random bytes, a truncated file, another
``.npz``, another format tag or version, a digest mismatch, programs that are
not trees) with :class:`gprobot.errors.UsageError` naming the file and why;
it never writes.  :func:`save` writes a temporary file in the same
directory, fsyncs it and renames it over the old one, so a crash at any point
leaves either the previous checkpoint or the new one, never a mix.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import errors, tree
from .config import GPConfig, from_dict, to_dict

FORMAT = "gprobot-checkpoint"
VERSION = 1
FILENAME = "checkpoint.npz"
_ARRAYS = ("meta", "codes", "offsets", "raw", "best_codes")


# --- atomic writes ------------------------------------------------------------------
def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Replace ``path`` with ``data`` atomically (temp file in the same dir, fsync, os.replace)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:                               # make the rename itself durable (POSIX)
        dfd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)


def atomic_write_text(path: Path | str, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


# --- the checkpoint ---------------------------------------------------------------------
@dataclass(frozen=True)
class Checkpoint:
    """The state of a run after generation ``generation`` was evaluated."""

    generation: int               # the last evaluated generation (0-based)
    population: tree.Population   # that generation
    raw: np.ndarray               # its raw fitness
    rng_state: dict               # rng.bit_generator.state before breeding the next one
    history: tuple                # stats dicts of generations 0..generation
    best_codes: np.ndarray        # best so far
    best_raw: float
    best_generation: int
    config: GPConfig
    seed: int
    settings: dict | None = None


def _digest(arrays: dict) -> np.ndarray:
    h = hashlib.sha256()
    for name in _ARRAYS:
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(a.tobytes())
    return np.frombuffer(h.digest(), dtype=np.uint8).copy()


def dumps(state: Checkpoint) -> bytes:
    """The checkpoint as the bytes of an ``.npz`` file."""
    meta = {
        "format": FORMAT, "version": VERSION,
        "generation": int(state.generation),
        "rng_state": state.rng_state,
        "history": list(state.history),
        "best_raw": float(state.best_raw),
        "best_generation": int(state.best_generation),
        "config": to_dict(state.config),
        "seed": int(state.seed),
        "settings": state.settings,
        "numpy": np.__version__,
    }
    arrays = {
        "meta": np.frombuffer(json.dumps(meta).encode("utf-8"), dtype=np.uint8),
        "codes": np.ascontiguousarray(state.population.codes, dtype=np.uint8),
        "offsets": np.ascontiguousarray(state.population.offsets, dtype=np.int64),
        "raw": np.ascontiguousarray(state.raw, dtype=np.float64),
        "best_codes": np.ascontiguousarray(state.best_codes, dtype=np.uint8),
    }
    arrays["sha256"] = _digest(arrays)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def save(path: Path | str, state: Checkpoint) -> None:
    """Write ``state`` to ``path`` atomically."""
    atomic_write_bytes(path, dumps(state))


def _refuse(path, why: str) -> errors.UsageError:
    return errors.UsageError(f"{path}: not a usable gprobot checkpoint: {why}",
                             hint="the file was left untouched; resume from another directory or start a new run")


def load(path: Path | str) -> Checkpoint:
    """Read and check a checkpoint; raise ``UsageError`` saying why if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise errors.UsageError(f"{path}: no checkpoint there",
                                hint="give the output directory of an earlier run")
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic != b"PK\x03\x04":                    # every .npz is a zip archive
        raise _refuse(path, "not an .npz (zip) file" + (" (empty)" if not magic else ""))
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in (*_ARRAYS, "sha256") if k not in z.files]
            if missing:
                raise _refuse(path, f"missing {', '.join(missing)} (another .npz file?)")
            arrays = {k: z[k] for k in (*_ARRAYS, "sha256")}
    except errors.UsageError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, RuntimeError) as exc:
        raise _refuse(path, f"cannot read it as .npz ({exc.__class__.__name__}: {exc})") from None
    try:
        meta = json.loads(arrays["meta"].astype(np.uint8).tobytes().decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise _refuse(path, f"bad metadata ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        tag = meta.get("format") if isinstance(meta, dict) else None
        raise _refuse(path, f"format tag {tag!r}, expected {FORMAT!r}")
    if meta.get("version") != VERSION:
        raise _refuse(path, f"format version {meta.get('version')!r}; this gprobot reads version {VERSION}")
    if not np.array_equal(arrays["sha256"], _digest(arrays)):
        raise _refuse(path, "its SHA-256 digest does not match its contents (corrupt)")
    try:
        config = from_dict(GPConfig, meta["config"])
        codes = arrays["codes"].astype(np.uint8)
        offsets = arrays["offsets"].astype(np.int64)
        if offsets[0] != 0 or offsets[-1] != len(codes) or np.any(np.diff(offsets) < 1):
            raise ValueError("bad population offsets")
        programs = [codes[offsets[i]:offsets[i + 1]] for i in range(len(offsets) - 1)]
        population = tree.population_of(programs)
        raw = arrays["raw"].astype(np.float64)
        if raw.shape != (len(population),):
            raise ValueError("raw fitness does not match the population")
        best_codes = tree.validate(arrays["best_codes"]).astype(np.uint8)
        state = Checkpoint(
            generation=int(meta["generation"]), population=population, raw=raw,
            rng_state=meta["rng_state"], history=tuple(meta["history"]),
            best_codes=best_codes, best_raw=float(meta["best_raw"]),
            best_generation=int(meta["best_generation"]), config=config,
            seed=int(meta["seed"]), settings=meta["settings"])
        if len(state.history) != state.generation + 1:
            raise ValueError("history length does not match the generation")
        rng = np.random.Generator(np.random.PCG64())
        rng.bit_generator.state = state.rng_state
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise _refuse(path, f"inconsistent contents ({exc.__class__.__name__}: {exc})") from None
    return state
