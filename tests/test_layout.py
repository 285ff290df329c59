"""The layout the README promises, checked on the source: one namespace, imports one way
(schemas <- stages <- flows), no import cycles, no private names across modules, and every
topic spelled only in schemas/topics.py."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = {"schemas": "matlens.schemas", "stages": "matlens.stages", "flows": "matlens.flows"}
LAYER = {"matlens.schemas": 0, "matlens.stages": 1, "matlens.flows": 2}


def _modules() -> dict[str, Path]:
    out = {}
    for folder, package in PACKAGES.items():
        for path in (ROOT / folder).rglob("*.py"):
            rel = path.relative_to(ROOT / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([package, *parts])] = path
    return out


def _imports(name: str, path: Path) -> list[tuple[str, list[str]]]:
    """(module, imported names) of every import in a module, relative ones resolved."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            found.append((base, [a.name for a in node.names]))
        elif isinstance(node, ast.Import):
            found.extend((a.name, []) for a in node.names)
    return found


def test_nothing_imports_the_bare_folder_names():
    bad = [(m, mod) for m, p in _modules().items() for mod, _ in _imports(m, p)
           if mod.split(".")[0] in PACKAGES]
    assert bad == []


def test_imports_go_one_way_schemas_stages_flows():
    bad = []
    for m, p in _modules().items():
        mine = LAYER[".".join(m.split(".")[:2])]
        for mod, _ in _imports(m, p):
            if mod.startswith("matlens.") and LAYER.get(".".join(mod.split(".")[:2]), 0) > mine:
                bad.append((m, mod))
    assert bad == []


def test_no_module_imports_a_private_name_of_another():
    bad = [(m, mod, n) for m, p in _modules().items() for mod, names in _imports(m, p)
           if mod.startswith("matlens.") for n in names if n.startswith("_")]
    assert bad == []


def test_no_import_cycles_among_module_level_imports():
    modules = _modules()
    graph = {}
    for m, p in modules.items():
        tree = ast.parse(p.read_text())
        deps = set()
        for node in tree.body:  # module level only: a function's local import is deliberate laziness
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("matlens."):
                deps.add(node.module)
                deps.update(f"{node.module}.{a.name}" for a in node.names)
        graph[m] = {d for d in deps if d in modules and d != m}
    state: dict[str, int] = {}

    def visit(m, stack):
        state[m] = 1
        for d in graph[m]:
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack + [m, d]))
            if d not in state:
                visit(d, stack + [m])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [])


def test_topics_are_spelled_only_in_schemas_topics():
    from matlens.schemas import topics

    names = {v for k, v in vars(topics).items() if k.isupper() and isinstance(v, str) and v.startswith("/")}
    pattern = re.compile(r"""["'](/[\w/]+)["']""")
    bad = []
    for m, p in _modules().items():
        if m == "matlens.schemas.topics":
            continue
        code = [ln for ln in p.read_text().splitlines() if not ln.lstrip().startswith("#")]
        bad += [(m, t) for ln in code for t in pattern.findall(ln) if t in names]
    assert bad == []
