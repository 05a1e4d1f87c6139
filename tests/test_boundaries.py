"""The one-way rules between the packages, read from every import statement of the code (module level and inside
functions), and the service's own import closure at run time. The packages, from the bottom up:

    common   -> nothing of the project  (the bottom: atomic files and locks, the host, the artifact manifest's one
                                          definition in common/manifest.py, which export writes and the service and
                                          `vxp eval ARTIFACTS` read)
    model    -> common                  (training does not lean on the server or the command line)
    export   -> model, common           (not model.train: it loads networks through model.nets.loaders and scores
                                          the image encoder variants with model.eval's recall, as `vxp eval` does)
    service  -> common                  (the service knows the model only through the artifact folder)
    vxp (cli, demo, bench) sits on top: it may import everything.
Inside model: model.nets -> model.data, config, errors (networks do not know how they are trained or evaluated);
model.data, model.convert, model.synth -> no networks, training or evaluation; model.eval -> not model.train.

Besides: no import cycle among the project's modules, and no project import inside a function (which is how a
cycle or an upward import hides) but the few in LOCAL_IMPORTS, each with its reason.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "model", "export", "service", "vxp")

# package -> the packages below it that it may import
LAYERS: dict[str, tuple[str, ...]] = {
    "common": (),
    "model": ("common",),
    "export": ("model", "common"),
    "service": ("common",),
    "vxp": ("common", "model", "export", "service"),
}
ABOVE = {package: tuple(p for p in PACKAGES if p != package and p not in below) for package, below in LAYERS.items()}

# module prefix -> prefixes it must not import (the first matching rule, longest prefix first, applies)
FORBIDDEN: dict[str, tuple[str, ...]] = {
    **ABOVE,
    "export": (*ABOVE["export"], "model.train"),
    "model.nets": ("model.train", "model.eval", "model.convert", "model.synth", *ABOVE["model"]),
    "model.data": ("model.nets", "model.train", "model.eval", *ABOVE["model"]),
    "model.convert": ("model.nets", "model.train", "model.eval", *ABOVE["model"]),
    "model.synth": ("model.nets", "model.train", "model.eval", *ABOVE["model"]),
    "model.eval": ("model.train", *ABOVE["model"]),
}

# (module, imported prefix) -> why that project import waits inside a function
LOCAL_IMPORTS: dict[tuple[str, str], str] = {
    ("vxp.demo", "model"): "`vxp serve` runs on the base install (the service alone): model.data and model.synth need"
                           " the training dependencies, which only --demo (it builds the demo town) loads",
    ("service.cli", "service"): "`vxp serve --help` and a bad setting's one-line error come without loading FastAPI"
                                " and the app (0.6 s)",
}


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPOSITORY).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(source: str) -> list[tuple[int, str, bool]]:
    """(line, imported module, inside a function) for every import in the source; `from a import b` counts as a.b
    too, since b may be a module."""
    found = []

    def visit(node: ast.AST, local: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                found.extend((child.lineno, alias.name, local) for alias in child.names)
            elif isinstance(child, ast.ImportFrom) and child.module and child.level == 0:
                found.append((child.lineno, child.module, local))
                found.extend((child.lineno, f"{child.module}.{alias.name}", local) for alias in child.names)
            visit(child, local or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)))

    visit(ast.parse(source), False)
    return found


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def _project(name: str) -> bool:
    return any(_within(name, package) for package in PACKAGES)


def violations(module: str, source: str) -> list[str]:
    rule = next((FORBIDDEN[p] for p in sorted(FORBIDDEN, key=len, reverse=True) if _within(module, p)), ())
    return [
        f"{line}: {module} imports {imported}"
        for line, imported, _ in _imports(source)
        if any(_within(imported, bad) for bad in rule)
    ]


def local_imports(module: str, source: str) -> list[str]:
    """The project imports inside functions of `module` that LOCAL_IMPORTS does not give a reason for, one line each
    (the first module a statement names)."""
    found: dict[int, str] = {}
    for line, imported, local in _imports(source):
        if local and _project(imported) and not any(module == m and _within(imported, p) for m, p in LOCAL_IMPORTS):
            found.setdefault(line, imported)
    return [f"{line}: {module} imports {imported} inside a function" for line, imported in found.items()]


def import_graph(sources: dict[str, str]) -> dict[str, set[str]]:
    """module -> the project modules it imports (at module level or inside a function). `from a import b` is an
    edge to a.b where that is a module, else to a; `import a.b.c` to the longest of a.b.c, a.b, a that is one."""
    graph: dict[str, set[str]] = {module: set() for module in sources}
    for module, source in sources.items():
        for _, imported, _ in _imports(source):
            target = imported
            while target and target not in sources:
                target = target.rpartition(".")[0]
            if target and target != module:
                graph[module].add(target)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[tuple[list[str], list[str]]]:
    """Per strongly connected component of more than one module (Tarjan): its modules, and one cycle through the
    first of them as a closed path."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    components: list[list[str]] = []

    def connect(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for successor in sorted(graph[node]):
            if successor not in index:
                connect(successor)
                low[node] = min(low[node], low[successor])
            elif successor in stack:
                low[node] = min(low[node], index[successor])
        if low[node] == index[node]:
            component = []
            while (member := stack.pop()) != node:
                component.append(member)
            components.append(sorted([*component, node]))

    for node in sorted(graph):
        if node not in index:
            connect(node)
    return [(component, _closed_path(graph, component)) for component in components if len(component) > 1]


def _closed_path(graph: dict[str, set[str]], component: list[str]) -> list[str]:
    """A shortest path from the component's first module back to itself, through the component."""
    start, members = component[0], set(component)
    previous: dict[str, str] = {}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for successor in sorted(graph[node] & members):
                if successor == start:
                    path = [node]
                    while path[-1] != start:
                        path.append(previous[path[-1]])
                    return [start, *reversed(path[:-1]), start]
                if successor not in previous:
                    previous[successor] = node
                    following.append(successor)
        frontier = following
    raise AssertionError(f"{component} is no cycle")


def _sources() -> dict[str, str]:
    paths = [p for package in PACKAGES for p in sorted((REPOSITORY / package).rglob("*.py"))]
    return {_module_name(p): p.read_text() for p in paths}


def _path(module: str) -> str:
    path = Path(*module.split("."))
    return str(path / "__init__.py" if (REPOSITORY / path).is_dir() else path.with_suffix(".py"))


def test_every_package_keeps_to_its_direction() -> None:
    sources = _sources()
    assert len(sources) > 60
    found = [f"{_path(m)}:{v}" for m, source in sources.items() for v in violations(m, source)]
    assert found == [], "\n".join(found)


def test_the_rules_catch_a_wrong_way_import() -> None:
    source = "import torch\n\ndef f():\n    from model.train.runner import fit\n    import service.store\n"
    assert violations("model.nets.probe", source) == [
        "4: model.nets.probe imports model.train.runner",
        "4: model.nets.probe imports model.train.runner.fit",
        "5: model.nets.probe imports service.store",
    ]
    assert violations("vxp.bench.probe", source) == []  # the drivers may import anything
    assert violations("model.train.probe", "from common.fsio import atomic_file\nimport vxp.cli\n") == [
        "2: model.train.probe imports vxp.cli"
    ]
    assert violations("common.probe", "from model.errors import VxpError\n") == [
        "1: common.probe imports model.errors", "1: common.probe imports model.errors.VxpError"
    ]
    assert violations("service.probe", "import export.folder\n") == ["1: service.probe imports export.folder"]
    assert violations("export.probe", "from model.train import runner\n")[0] == "1: export.probe imports model.train"


def test_the_import_graph_has_no_cycle() -> None:
    found = cycles(import_graph(_sources()))
    assert found == [], "\n".join(f"{', '.join(members)}: {' -> '.join(path)}" for members, path in found)


def test_a_cycle_is_found_and_reported_as_its_path() -> None:
    sources = {
        "model.a": "from model.b import thing\n",
        "model.b": "import common.c\n\ndef f():\n    from model.a import other\n",  # the function-local half
        "common.c": "import numpy\n",
        "vxp.d": "import model.a\nimport vxp\n",
        "vxp": "",
    }
    graph = import_graph(sources)
    assert graph == {"model.a": {"model.b"}, "model.b": {"common.c", "model.a"}, "common.c": set(),
                     "vxp.d": {"model.a", "vxp"}, "vxp": set()}
    assert cycles(graph) == [(["model.a", "model.b"], ["model.a", "model.b", "model.a"])]
    sources["common.c"] = "from model import b\n"  # three in one component
    assert cycles(import_graph(sources)) == [(["common.c", "model.a", "model.b"],
                                              ["common.c", "model.b", "common.c"])]
    del sources["model.b"]
    assert cycles(import_graph(sources)) == []


def test_no_project_import_hides_in_a_function() -> None:
    found = [f"{_path(m)}:{v}" for m, source in _sources().items() for v in local_imports(m, source)]
    assert found == [], "\n".join(found)


def test_a_function_local_import_is_found_unless_its_reason_is_given() -> None:
    source = ("import json\nfrom model.errors import VxpError\n\n"
              "def f():\n    import numpy\n    from model.data.format import read_dataset\n\n"
              "class C:\n    def g(self):\n        import service.store\n")
    assert local_imports("vxp.probe", source) == [
        "6: vxp.probe imports model.data.format inside a function",
        "10: vxp.probe imports service.store inside a function",
    ]
    assert local_imports("vxp.demo", source) == ["10: vxp.demo imports service.store inside a function"]  # its reason
    assert all(reason for reason in LOCAL_IMPORTS.values())


def test_the_running_service_loads_neither_model_nor_export() -> None:
    code = (
        "import sys, service.main, service.cli, service.jobs, service.encoders, service.formats\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('model', 'export', 'vxp'))\n"
        "print(','.join(bad))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPOSITORY)
    assert result.stdout.strip() == "", f"the service imported {result.stdout.strip()}"
