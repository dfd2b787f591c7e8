"""Shared helpers of the robust test files (test_robust*.py): the CLI, a run stopped by Ctrl-C, the experiment."""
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
