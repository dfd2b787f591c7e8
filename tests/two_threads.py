"""Run a script in a child process that numba lets use 2 threads.

This process may have been limited to one thread (``NUMBA_NUM_THREADS=1``, or a machine with
one core), and numba fixes its thread count at its first launch, so a test that compares thread
counts runs its work in a fresh interpreter and reads the JSON the script prints.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys


def run_with_two_threads(script: str, timeout_s: float = 600) -> dict:
    env = dict(os.environ, NUMBA_NUM_THREADS="2")
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True,
                          timeout=timeout_s)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout)
