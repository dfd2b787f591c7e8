"""gprobot: tree GP for sonar corridor-following on an RWI B21, its simulator and its robot bridge.

Importing the package points numba's on-disk cache at a directory keyed by a
digest of the kernel sources (:func:`numba_cache_dir`).  numba's own check
looks only at the file that holds a ``cache=True`` function, so a kernel whose
callee in another file changed would load stale machine code; with the key, a
change to any kernel source or to a module a kernel imports starts a fresh
cache.  An explicit ``NUMBA_CACHE_DIR`` is respected: the keyed directory is
made inside it.  This runs before any gprobot module imports numba.
"""
from __future__ import annotations

import hashlib
import os
import re
import sys
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
CACHE_PREFIX = "gprobot-"
_DIGEST_CHARS = 16

_USES_NUMBA = re.compile(r"^\s*(import numba|from numba)\b", re.M)
_FROM_IMPORT = re.compile(r"^\s*from\s+(\.+[\w.]*|gprobot[\w.]*)\s+import\s+(\([^)]*\)|[^\n#]+)", re.M)
_PLAIN_IMPORT = re.compile(r"^\s*import\s+(gprobot[\w.]*)", re.M)


def _module_file(root: Path, parts: list[str]) -> Path | None:
    base = root.joinpath(*parts)
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if parts and candidate.is_file():
            return candidate
    return None


def _imported_files(root: Path, path: Path, text: str) -> set[Path]:
    """The package's own modules that ``path`` imports (at any level of the file)."""
    package = list(path.relative_to(root).parent.parts)
    out: set[Path] = set()
    for target, names in _FROM_IMPORT.findall(text):
        if target.startswith("."):
            dots = len(target) - len(target.lstrip("."))
            up = package[:len(package) - (dots - 1)] if dots > 1 else package
            parts = up + [p for p in target.lstrip(".").split(".") if p]
        else:
            parts = target.split(".")[1:]
        module = _module_file(root, parts)
        if module is not None:
            out.add(module)
        for name in re.findall(r"\w+(?:\s+as\s+\w+)?", names.strip("()")):
            sub = _module_file(root, parts + [name.split()[0]])
            if sub is not None:
                out.add(sub)
    for target in _PLAIN_IMPORT.findall(text):
        module = _module_file(root, target.split(".")[1:])
        if module is not None:
            out.add(module)
    return out


def kernel_sources(root: Path = PACKAGE_DIR) -> list[Path]:
    """The modules that use numba and every package module they import, transitively (sorted)."""
    texts = {p: p.read_text(encoding="utf-8") for p in sorted(root.rglob("*.py"))}
    todo = [p for p, t in texts.items() if _USES_NUMBA.search(t)]
    seen = set(todo)
    while todo:
        path = todo.pop()
        for dep in _imported_files(root, path, texts[path]):
            if dep not in seen and dep in texts:
                seen.add(dep)
                todo.append(dep)
    return sorted(seen)


def kernel_digest(root: Path = PACKAGE_DIR) -> str:
    """A short SHA-256 of the kernel sources' paths and bytes."""
    h = hashlib.sha256()
    for path in kernel_sources(root):
        h.update(path.relative_to(root).as_posix().encode())
        h.update(b"\0")
        h.update(path.read_bytes())
        h.update(b"\0")
    return h.hexdigest()[:_DIGEST_CHARS]


def _default_cache_base() -> Path:
    pycache = PACKAGE_DIR / "__pycache__"
    if os.access(PACKAGE_DIR, os.W_OK) and (not pycache.exists() or os.access(pycache, os.W_OK)):
        return pycache / "numba"
    xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(xdg) / "gprobot" / "numba"


def numba_cache_dir() -> Path:
    """Where numba caches gprobot's kernels: ``<base>/gprobot-<digest>``.

    ``<base>`` is ``NUMBA_CACHE_DIR`` when set (a value that already is a keyed
    directory, as a child process inherits it, counts as its parent), else the
    package's ``__pycache__/numba`` or, if that is read-only, the user cache.
    """
    given = os.environ.get("NUMBA_CACHE_DIR", "")
    if given:
        base = Path(given)
        if re.fullmatch(re.escape(CACHE_PREFIX) + f"[0-9a-f]{{{_DIGEST_CHARS}}}", base.name):
            base = base.parent
    else:
        base = _default_cache_base()
    return base / f"{CACHE_PREFIX}{kernel_digest()}"


def _use_keyed_numba_cache() -> None:
    path = str(numba_cache_dir())
    os.environ["NUMBA_CACHE_DIR"] = path           # read by numba at import, and by child processes
    config = sys.modules.get("numba.core.config")
    if config is not None:                         # numba was imported first: tell it directly
        config.CACHE_DIR = path


_use_keyed_numba_cache()
