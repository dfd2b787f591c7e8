"""The package's shape: no import cycles, one list of end reasons, a numba cache keyed by the kernel sources."""
from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import gprobot

PACKAGE = Path(gprobot.__file__).resolve().parent
MODULES = sorted(".".join(("gprobot",) + p.relative_to(PACKAGE).with_suffix("").parts).removesuffix(".__init__")
                 for p in PACKAGE.rglob("*.py"))


def _module_of(path: Path) -> str:
    return ".".join(("gprobot",) + path.relative_to(PACKAGE).with_suffix("").parts).removesuffix(".__init__")


def _imports(path: Path) -> set[str]:
    """gprobot modules imported anywhere in the file (functions included: a lazy import is still an edge)."""
    name = _module_of(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for a in node.names:            # a submodule by name, else a name from the module itself
                sub = f"{target}.{a.name}"
                out.add(sub if sub in MODULES else target)
    return {m for m in out if m in MODULES and m != name}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}          # 1 = on the path, 2 = done
    path: list[str] = []

    def visit(m):
        state[m] = 1
        path.append(m)
        for dep in sorted(graph[m]):
            if state.get(dep) == 1:
                return path[path.index(dep):] + [dep]
            if dep not in state:
                found = visit(dep)
                if found:
                    return found
        state[m] = 2
        path.pop()
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_no_import_cycle_among_gprobot_modules():
    graph = {_module_of(p): _imports(p) for p in PACKAGE.rglob("*.py")}
    # package __init__ files are imported with any submodule; they must import no submodule
    assert graph["gprobot"] == set()
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))


def test_every_module_imports():
    code = "import importlib, sys\nfor m in sys.argv[1:]:\n    importlib.import_module(m)"
    importable = [m for m in MODULES if not m.endswith(".__main__")]     # a __main__ runs its command
    subprocess.run([sys.executable, "-c", code, *importable], check=True, capture_output=True, timeout=300)


def test_one_list_of_end_reasons():
    from gprobot import outcome, runlog
    from gprobot.b21 import guards
    from gprobot.sim import kernel
    assert set(outcome.SIM_REASONS) <= set(outcome.END_REASONS)
    assert set(outcome.GUARD_REASONS) <= set(outcome.END_REASONS) and outcome.TIME_LIMIT not in outcome.GUARD_REASONS
    assert outcome.INCOMPLETE not in outcome.END_REASONS
    # the producers use exactly their subset (with the simulator's codes as indices)
    assert tuple(kernel.REASONS) == outcome.SIM_REASONS
    assert (kernel.REASON_TIME, kernel.REASON_SONAR, kernel.REASON_BUMP) == \
        (outcome.REASON_TIME, outcome.REASON_SONAR, outcome.REASON_BUMP)
    assert tuple(guards.REASONS) == outcome.GUARD_REASONS
    assert tuple(runlog.END_REASONS) == outcome.END_REASONS


def test_moved_names_have_one_home_and_no_alias_left():
    import importlib.util
    from gprobot import evolve, fitness, tree
    assert importlib.util.find_spec("gprobot.sim.fitness") is None      # the old module is gone
    assert not hasattr(evolve, "population_of") and not hasattr(evolve, "program_depths")
    assert callable(tree.population_of) and callable(tree.program_depths)
    # evolve uses the one FitnessResult and adjusted fitness, it defines none of its own
    assert evolve.FitnessResult is fitness.FitnessResult and evolve.adjusted is fitness.adjusted


# --- the numba cache is keyed by the kernel sources ----------------------------------------
def _copy_of_package(tmp_path) -> Path:
    root = tmp_path / "gprobot"
    shutil.copytree(PACKAGE, root, ignore=shutil.ignore_patterns("__pycache__"))
    return root


def test_kernel_sources_are_the_numba_modules_and_what_they_import():
    names = {p.relative_to(PACKAGE).as_posix() for p in gprobot.kernel_sources()}
    assert {"sim/kernel.py", "interpreter.py", "tree.py", "fitness.py"} <= names
    assert "config.py" in names                      # imported by kernels, so its constants count
    assert not any(n.startswith("commands/") for n in names) and "cli.py" not in names


def test_editing_a_callee_changes_the_cache_key_and_editing_a_command_does_not(tmp_path):
    root = _copy_of_package(tmp_path)
    before = gprobot.kernel_digest(root)
    assert before == gprobot.kernel_digest(PACKAGE)
    with open(root / "commands" / "eval.py", "a", encoding="utf-8") as f:
        f.write("\n# a comment\n")
    assert gprobot.kernel_digest(root) == before
    # kernel.py's compiled loop calls fitness.case_raw_fitness: its edit must start a fresh cache
    with open(root / "fitness.py", "a", encoding="utf-8") as f:
        f.write("\n# a comment\n")
    assert gprobot.kernel_digest(root) != before


def _cache_dir_in_child(env: dict) -> str:
    code = "import gprobot, numba; print(numba.config.CACHE_DIR)"
    env = {k: v for k, v in env.items() if v is not None}
    return subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True,
                          text=True, timeout=120).stdout.strip()


def test_an_explicit_numba_cache_dir_gets_a_keyed_subdirectory_once(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))
    keyed = _cache_dir_in_child(env)
    assert keyed == str(tmp_path / f"gprobot-{gprobot.kernel_digest()}")
    # a child process inherits the keyed value and keeps it (no nesting)
    assert _cache_dir_in_child(dict(os.environ, NUMBA_CACHE_DIR=keyed)) == keyed


def test_numba_imported_first_still_gets_the_keyed_directory(tmp_path):
    code = "import numba, gprobot; print(numba.config.CACHE_DIR)"
    out = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path)),
                         check=True, capture_output=True, text=True, timeout=120).stdout.strip()
    assert out == str(tmp_path / f"gprobot-{gprobot.kernel_digest()}")

