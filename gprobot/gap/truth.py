"""Sealed truth files: what a pseudo-reality really carried.

The recorder writes the effects it hid into a separate file; the blind
validation scorer reads it after the diagnosis has spoken.  The diagnosis
never imports this module (``tests/test_gap_blind.py`` checks that), and the
file is sealed - base64 of the JSON, with its SHA-256 - so that a glance at
it, or a grep over a log directory, does not reveal the effect.  Sealing is
against accidents, not against an adversary.
"""
from __future__ import annotations

import base64
import hashlib
import json
from pathlib import Path

from ..errors import UsageError

FORMAT = "gprobot-sealed-truth"


def seal(truth: dict, path: str | Path) -> Path:
    """Write ``truth`` (JSON-able) sealed to ``path``; refuses to overwrite."""
    path = Path(path)
    payload = json.dumps(truth, sort_keys=True).encode("utf-8")
    doc = {"format": FORMAT, "version": 1, "sha256": hashlib.sha256(payload).hexdigest(),
           "sealed": base64.b64encode(payload).decode("ascii")}
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with open(path, "x", encoding="utf-8") as f:
            json.dump(doc, f)
            f.write("\n")
    except FileExistsError:
        raise UsageError(f"truth file {path} already exists; refusing to overwrite it") from None
    return path


def unseal(path: str | Path) -> dict:
    """Read a sealed truth file (the scorer's side)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        payload = base64.b64decode(doc["sealed"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UsageError(f"cannot read sealed truth file {path}: {exc}") from None
    if doc.get("format") != FORMAT or hashlib.sha256(payload).hexdigest() != doc.get("sha256"):
        raise UsageError(f"{path} is not an intact sealed truth file")
    return json.loads(payload)
