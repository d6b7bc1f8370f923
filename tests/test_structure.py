"""The structure of the package: imports run ``cli → pipeline → {maths, video, ba} → io``, no cycles, and
no module over 400 lines without a reason in its docstring.

Parsed from the source (``ast``), lazy imports inside functions included: a
function-level import is as much a dependency as a module-level one.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "tensorhand"

#: layer of every top-level unit (a module or subpackage of tensorhand); an import may go to
#: the same or a lower layer only, and within the stage layer as STAGE_MAY_IMPORT says
LAYERS = {
    "io": 0,
    "stage": 1,
    "pipeline": 2,
    "cli": 3,
}
UNITS = {
    # io layer: files in and out, errors, the shape check, the data records read from files
    "tensorhand": "io", "io": "io", "errors": "io", "_checks": "io", "problems": "io", "layout": "io",
    "board": "io", "_configs": "io",
    # stages: maths (pure tensor code), video (media, sync, detection), ba (bundle adjustment)
    "geometry": "maths", "pose": "maths", "selection": "maths", "angles": "maths", "intercalib": "maths",
    "screen": "maths", "rest": "maths", "fused": "maths", "rigcheck": "maths", "filtering": "maths",
    "compare": "maths", "rig_tensors": "maths", "_compile": "maths", "registration": "maths", "rig_resection": "maths",
    "board_pattern": "maths", "segment_frame": "maths", "truth_angles": "maths", "compare_inputs": "maths",
    "video": "video",
    "ba": "ba",
    # pipeline: detections/videos → rig and angles, and what is built on whole runs
    "pipeline": "pipeline", "engine": "pipeline", "session_tensors": "pipeline", "fused_stage": "pipeline",
    "synth": "pipeline", "testing": "pipeline",
    "report": "pipeline", "export": "pipeline",
    "cli": "cli", "__main__": "cli",
    # batch: studies of many sessions, each a ``process`` run with its command-line options (parsed by
    # cli.process's own parser), so it sits with the command line
    "batch": "cli",
}
GROUP_LAYER = {"io": "io", "maths": "stage", "video": "stage", "ba": "stage", "pipeline": "pipeline", "cli": "cli"}
#: within the stage layer: video/ uses no maths of the other stages and no ba; maths uses neither
#: video nor ba; ba may use the maths (poses, geometry)
STAGE_MAY_IMPORT = {"maths": {"maths"}, "video": {"video"}, "ba": {"ba", "maths"}}

#: imports that break the rules today, each with the reason and who is to fix it (keep this short;
#: an entry that no longer occurs fails the test, so the list cannot go stale). Empty: the rules hold.
KNOWN: dict[tuple[str, str], str] = {}
#: the same for cycles (sorted module lists)
KNOWN_CYCLES: dict[tuple[str, ...], str] = {}


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def import_graph(root: Path = PACKAGE) -> dict[str, set[str]]:
    """module → the tensorhand modules it imports (``from pkg import name`` counts ``pkg.name`` when a module)."""
    files = {_module_name(p, root): p for p in sorted(root.rglob("*.py"))}
    graph: dict[str, set[str]] = {}
    for mod, path in files.items():
        pkg = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        out: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                out |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                out.add(target)
                out |= {f"{target}.{a.name}" for a in node.names}
        graph[mod] = {m for m in out if m in files and m != mod}
    return graph


def _unit(mod: str) -> str:
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def violations(graph: dict[str, set[str]]) -> dict[tuple[str, str], str]:
    """(importer, imported) → why the import breaks the layering."""
    bad = {}
    for mod, targets in graph.items():
        a = UNITS.get(_unit(mod))
        for t in targets:
            b = UNITS.get(_unit(t))
            if a is None or b is None or a == b == "pipeline" or _unit(mod) == _unit(t):
                continue
            la, lb = LAYERS[GROUP_LAYER[a]], LAYERS[GROUP_LAYER[b]]
            if lb > la:
                bad[(mod, t)] = f"{a} imports the higher layer {b}"
            elif lb == la == LAYERS["stage"] and b not in STAGE_MAY_IMPORT[a]:
                bad[(mod, t)] = f"{a} imports the stage {b}"
    return bad


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _graph_without_package_inits(graph):
    # a package's __init__ importing its own submodules (re-exports) is not a cycle of design
    return {m: {t for t in ts if not (t.startswith(m + ".") or m.startswith(t + "."))} for m, ts in graph.items()}


def test_every_unit_has_a_layer():
    missing = sorted({_unit(m) for m in import_graph()} - set(UNITS))
    assert not missing, f"give these tensorhand units a layer in UNITS: {missing}"


def test_imports_run_one_way():
    bad = violations(import_graph())
    new = {k: v for k, v in bad.items() if k not in KNOWN}
    assert not new, "imports against cli → pipeline → {maths, video, ba} → io:\n" + "\n".join(
        f"  {a} → {b}: {why}" for (a, b), why in sorted(new.items()))
    gone = sorted(set(KNOWN) - set(bad))
    assert not gone, f"fixed, remove from KNOWN: {gone}"


def test_no_import_cycles():
    found = {tuple(c) for c in cycles(_graph_without_package_inits(import_graph()))}
    assert not found - set(KNOWN_CYCLES), f"import cycles: {sorted(found - set(KNOWN_CYCLES))}"
    assert not set(KNOWN_CYCLES) - found, f"fixed, remove from KNOWN_CYCLES: {sorted(set(KNOWN_CYCLES) - found)}"


def test_io_imports_only_io():
    graph = import_graph()
    bad = sorted((m, t) for m, ts in graph.items() if _unit(m) == "io" for t in ts
                 if _unit(t) not in ("io", "errors"))
    assert not bad, f"io/ imports outside io/ and errors: {bad}"


def test_the_checks_catch_a_violation_and_a_cycle(tmp_path):
    """The rules fail on a planted upward import (video → engine) and a planted cycle."""
    root = tmp_path / "tensorhand"
    (root / "video").mkdir(parents=True)
    (root / "__init__.py").write_text("")
    (root / "video" / "__init__.py").write_text("")
    (root / "video" / "media.py").write_text("def f():\n    from ..engine import run_engine\n")
    (root / "engine.py").write_text("from .pose import x\n")
    (root / "pose.py").write_text("from . import engine\n")
    graph = import_graph(root)
    assert ("tensorhand.video.media", "tensorhand.engine") in violations(graph)
    assert cycles(graph) == [["tensorhand.engine", "tensorhand.pose"]]


#: a module longer than this says why in its docstring, in a paragraph starting "Why one module:"
MAX_MODULE_LINES = 400
#: long modules without that paragraph today (shorten the list as they are split or explained; an entry whose
#: module is short again is harmless, but remove it)
KNOWN_LONG: dict[str, str] = {}  # module → why it may stay long for now (none: every long module says why)


def long_modules(root: Path = PACKAGE, limit: int = MAX_MODULE_LINES) -> dict[str, int]:
    """Modules over ``limit`` lines whose docstring gives no reason (``Why one module:``) → their length."""
    out = {}
    for p in sorted(root.rglob("*.py")):
        text = p.read_text()
        n = text.count("\n")
        doc = ast.get_docstring(ast.parse(text, str(p))) or ""
        if n > limit and "Why one module:" not in doc:
            out[p.relative_to(root.parent).as_posix()] = n
    return out


def test_long_modules_say_why():
    new = {m: n for m, n in long_modules().items() if m not in KNOWN_LONG}
    assert not new, (f"modules over {MAX_MODULE_LINES} lines: split them where a reader would look, or say why "
                     f"in a 'Why one module:' paragraph of the docstring: {new}")


def test_the_size_rule_catches_a_long_module(tmp_path):
    root = tmp_path / "tensorhand"
    root.mkdir()
    (root / "long.py").write_text('"""A module."""\n' + "x = 1\n" * 500)
    (root / "why.py").write_text('"""A module.\n\nWhy one module: it is a table.\n"""\n' + "x = 1\n" * 500)
    (root / "short.py").write_text('"""A module."""\n' + "x = 1\n" * 50)
    assert long_modules(root) == {"tensorhand/long.py": 501}
