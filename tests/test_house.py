"""The house: every import of ``hil`` goes down the floors (or stays on its floor), and no import runs in a circle.

Floors, lowest first (docs/architecture.md)::

    core  errors, toml_table, model, paths, control, delay, delay_models, scenario, can, rt, mcaplog
    sim   the offline simulator
    rig   the pure, time-injected nodes (node, plant, ecu, gateway, lockstep)
    run   the process side: orchestrator, node and gateway process loops, progress
    logs  what is made of a run: analysis, metrics, summary.json, reports, budgets
    cli   the ``hil`` commands (and the pytest plugin)

The imports are read from the source with :mod:`ast` (every ``import`` statement,
function-level ones included: a lazy import is still a dependency), so the test
needs no import of ``hil`` and sees what the interpreter would load.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "hil"

#: The one floor table: top-level name under ``hil`` -> floor (0 = lowest).
FLOORS: dict[str, int] = {
    # core: model code, configuration, buses, real-time primitives, the log format
    "__init__": 0, "errors": 0, "toml_table": 0, "model": 0, "paths": 0, "control": 0, "delay": 0,
    "delay_models": 0, "delay_stream": 0, "quantize": 0, "disturbance": 0, "scenario": 0, "can": 0, "rt": 0,
    "mcaplog": 0,
    # the offline simulator (and sweeps of it)
    "sim": 1, "sweep": 1,
    # the pure nodes
    "rig": 2,
    # the processes that drive them
    "run": 3,
    # what is made of a run
    "logs": 4,
    # the commands
    "cli": 5, "pytest_plugin": 5,
}
FLOOR_NAMES = ("core", "sim", "rig", "run", "logs", "cli")

#: Import circles known and owned by the engineers of those packages, each through a function-level import
#: (to be removed there; any other circle fails): the logger's writer <-> recorder; the design cache, read by
#: gains and q_filter, computing its entries live from them; the simulator and its compiled kernel.
KNOWN_CYCLES = {
    frozenset({"hil.mcaplog.writer", "hil.mcaplog.recorder"}),
    frozenset({"hil.control.design_cache", "hil.control.gains", "hil.control.q_filter"}),
    frozenset({"hil.sim.closed_loop", "hil.sim.kernel"}),
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The ``hil`` modules ``name`` imports (``from pkg import mod`` counts as ``pkg.mod``)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base_name = ".".join(base + ([node.module] if node.module else []))
            else:
                base_name = node.module or ""
            targets = [f"{base_name}.{a.name}" if f"{base_name}.{a.name}" in modules else base_name
                       for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in modules:  # ``import hil.x.y`` of a name inside a module
                t = t.rpartition(".")[0]
            if t.startswith("hil") and t != name:
                found.add(t)
    return found


def _floor(module: str) -> int:
    parts = module.split(".")
    top = parts[1] if len(parts) > 1 else "__init__"
    if top not in FLOORS:
        raise AssertionError(f"{module}: hil.{top} has no floor; add it to FLOORS in {Path(__file__).name} "
                             "(and to docs/architecture.md)")
    return FLOORS[top]


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def _cycles(graph: dict[str, set[str]]) -> list[set[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[set[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = set()
                while True:
                    x = stack.pop()
                    on_stack.discard(x)
                    comp.add(x)
                    if x == v:
                        break
                if len(comp) > 1:
                    out.append(comp)
    return out


def test_every_module_has_a_floor(graph):
    for name in graph:
        _floor(name)


def test_no_import_runs_up_the_house(graph):
    upward = sorted(f"{a} ({FLOOR_NAMES[_floor(a)]}) imports {b} ({FLOOR_NAMES[_floor(b)]})"
                    for a, targets in graph.items() for b in targets if _floor(b) > _floor(a))
    assert not upward, "imports running up the house:\n" + "\n".join(upward)


def test_no_import_circle(graph):
    circles = [sorted(c) for c in _cycles(graph) if frozenset(c) not in KNOWN_CYCLES]
    assert not circles, f"import circles: {circles}"


def test_the_checks_can_fail(tmp_path):
    # The same machinery on a made-up graph: an upward edge and a circle are found.
    fake = {"hil.logs.a": {"hil.cli.b"}, "hil.cli.b": {"hil.run.c"}, "hil.run.c": {"hil.logs.a"}}
    assert [sorted(c) for c in _cycles(fake)] == [["hil.cli.b", "hil.logs.a", "hil.run.c"]]
    assert any(_floor(b) > _floor(a) for a, t in fake.items() for b in t)
    modules = {"hil.run.x": Path("x"), "hil.run": Path("y"), "hil.logs.summary": Path("z")}
    probe = tmp_path / "probe.py"
    probe.write_text("from hil.logs import summary\nimport hil.run.x\n\ndef f():\n    from . import x\n",
                     encoding="utf-8")
    assert _imports("hil.run.y", probe, modules) == {"hil.logs.summary", "hil.run.x"}
