"""The package's rooms: no module imports from a room above its own (module- or function-level).

core (patch, state, rankers, selection, flops, hooks, layout, openvla, estimators, errors, cli, ...)
< tiny (test models) < adapters, policies.model < viz, libero < training < policies (BC training).
"""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "jnd_patch"
LEVEL = {"core": 0, "tiny": 1, "adapters": 2, "policies.model": 2, "viz": 3, "libero": 3, "training": 4,
         "policies": 5}


def room(module: str) -> str:
    name = module.removeprefix("jnd_patch").removeprefix(".")
    if name in ("tiny", "adapters", "viz", "policies.model"):
        return name
    for top in ("libero", "training", "policies"):
        if name == top or name.startswith(top + "."):
            return top
    return "core"


def imports() -> set[tuple[str, str]]:
    edges = set()
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        module = ".".join(("jnd_patch", *parts)).removesuffix(".__init__")
        package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
                target = ".".join([*base, *([node.module] if node.module else [])])
                names = [target] if node.module else [f"{target}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            edges |= {(module, t) for t in names if t.startswith("jnd_patch")}
    return edges


def test_no_import_runs_up_a_room():
    edges = imports()
    assert len(edges) > 50  # the walk saw the package
    upward = sorted(f"{a} -> {b}" for a, b in edges if LEVEL[room(b)] > LEVEL[room(a)])
    assert not upward, upward


def test_the_core_imports_nothing_but_the_core():
    edges = imports()
    core = {a for a, _ in edges if room(a) == "core"}
    assert {"jnd_patch.patch", "jnd_patch.estimators.model", "jnd_patch.estimators.io", "jnd_patch.layout"} <= core
    assert not sorted(f"{a} -> {b}" for a, b in edges if a in core and room(b) != "core")
