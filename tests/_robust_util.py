"""Shared helpers of the robust test files (test_robust*.py): the CLI, a run stopped by Ctrl-C, the experiment."""
import json
import sys
from pathlib import Path

from gprobot import cli, evolve


def run_cli(*args) -> int:
    """``gprobot ARGS...`` in this process; its exit status."""
    return cli.main([str(a) for a in args])


def run_cli_stopped(*args, stop_at: int = 0) -> int:
    """``gprobot evolve ...`` interrupted (KeyboardInterrupt, as Ctrl-C) once generation ``stop_at`` is done;
    its checkpoint is written before the progress call, so the run can be resumed from there."""
    real_run = evolve.run

    def stopping_run(*a, progress=None, **kw):
        def stop(g, st):
            progress(g, st)
            if g == stop_at:
                raise KeyboardInterrupt
        return real_run(*a, progress=stop, **kw)
    evolve.run = stopping_run
    try:
        return run_cli(*args)
    finally:
        evolve.run = real_run


def experiment():
    """The module experiments/robust_transfer.py."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import robust_transfer
    return robust_transfer


#: a diagnosis that stands in for the real one in the tiny experiment runs (a real one takes a minute)
CANNED_DIAGNOSIS = {"verdict": "identified", "spec": "latency:latency_s=0.3",
                    "effects": [{"name": "latency", "values": {"latency_s": 0.3}, "uncertainty": {"latency_s": 0.05}}],
                    "ambiguous_with": [], "seconds": 0.0}


def run_tiny_experiment(tmp_path, monkeypatch, *args, diagnosis=None):
    """``robust_transfer.py --tiny ARGS`` with the canned diagnosis (or ``diagnosis``); (module, its JSON
    document, the GP tasks it ran by method)."""
    import numba
    rt = experiment()
    monkeypatch.setenv("NUMBA_NUM_THREADS", str(numba.config.NUMBA_NUM_THREADS))
    canned = CANNED_DIAGNOSIS if diagnosis is None else diagnosis
    monkeypatch.setattr(rt, "METHODS", rt.METHODS)     # main() and merge_runs() set it: restored after the test
    monkeypatch.setattr(rt, "diagnose_task", lambda t: dict(canned))
    seen = []
    real_task = rt.evolve_task
    monkeypatch.setattr(rt, "evolve_task", lambda t: (seen.append(t), real_task(t))[1])
    assert rt.main(["--tiny", "--out", str(tmp_path), "--workers", "1", *args]) == 0
    doc = json.loads((tmp_path / "robust_transfer_quick.json").read_text())
    return rt, doc, {t["method"]: t for t in seen}


def learned_file(folder, name="fit.npz"):
    """A small learned-effect file that changes behaviour (a residual heading of 0.02 rad per period on
    identity sensing tables): test_learned's tables, written to ``folder/name``."""
    import test_learned
    return test_learned._file(Path(folder), name, motion=(0.0, 0.0, 0.02))
