"""The benchmark drivers (vxp/bench/) stand on the packages' library API, read from every import statement of their
code (module level and inside functions): no driver imports a command-line module (`*.cli`), none reaches for a
private (underscore) name of the project, and the training package is imported as `model.train`, the names its
docstring lists (model/train/__init__.py's __all__), not through its modules.

vxp/demo.py is held to the same rules but the first: it is `vxp serve --demo`, a command that extends `vxp serve`'s
arguments and run (service/cli.py)."""

from __future__ import annotations

import ast
from pathlib import Path

import model.train

REPOSITORY = Path(__file__).resolve().parents[2]
PROJECT = ("common", "model", "export", "service", "vxp")
TRAINING = "model.train"
DRIVERS = sorted((REPOSITORY / "vxp" / "bench").glob("*.py"))
DEMO = REPOSITORY / "vxp" / "demo.py"


def _training_api() -> set[str]:
    """The names in model/train/__init__.py's __all__, read without importing the package."""
    tree = ast.parse((REPOSITORY / "model" / "train" / "__init__.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets):
            return {ast.literal_eval(item) for item in node.value.elts}
    raise AssertionError("model/train/__init__.py has no __all__")


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _dotted(node: ast.expr) -> str | None:
    """`a.b.c` as a string; None for anything but names and attributes."""
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        inner = _dotted(node.value)
        return None if inner is None else f"{inner}.{node.attr}"
    return None


def findings(source: str, commands_allowed: bool = False) -> list[str]:
    """What a module's source breaks of the rules above, one line each."""
    api, tree = _training_api(), ast.parse(source)
    found, bound = [], set()  # bound: local names that stand for a project module or one of its names

    def check_module(line: int, module: str) -> None:
        parts = module.split(".")
        if not commands_allowed and "cli" in parts:
            found.append(f"{line}: imports the command-line module {module}")
        if any(_private(p) for p in parts):
            found.append(f"{line}: imports the private module {module}")
        if module.startswith(TRAINING + "."):
            found.append(f"{line}: imports {module}, not the training package's API (model.train)")

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.partition(".")[0] in PROJECT:
                    check_module(node.lineno, alias.name)
                    bound.add(alias.asname or alias.name.partition(".")[0])
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module.partition(".")[0] not in PROJECT:
                continue
            check_module(node.lineno, node.module)
            for alias in node.names:
                bound.add(alias.asname or alias.name)
                if _private(alias.name):
                    found.append(f"{node.lineno}: imports the private name {node.module}.{alias.name}")
                elif not commands_allowed and alias.name == "cli":
                    found.append(f"{node.lineno}: imports the command-line module {node.module}.cli")
                elif node.module == TRAINING and alias.name not in api:
                    found.append(f"{node.lineno}: imports {TRAINING}.{alias.name}, not in the training package's API")
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _private(node.attr):
            owner = _dotted(node.value)
            if owner is not None and owner.partition(".")[0] in bound:
                found.append(f"{node.lineno}: uses the private name {owner}.{node.attr}")
    return sorted(set(found), key=lambda f: (int(f.partition(":")[0]), f))


def test_no_driver_imports_a_command_line_module_a_private_name_or_a_training_module() -> None:
    assert len(DRIVERS) >= 10
    found = [f"{p.relative_to(REPOSITORY)}:{f}" for p in DRIVERS for f in findings(p.read_text())]
    found += [f"{DEMO.relative_to(REPOSITORY)}:{f}" for f in findings(DEMO.read_text(), commands_allowed=True)]
    assert found == [], "\n".join(found)


def test_the_check_catches_each_kind_of_bad_import() -> None:
    source = (
        "import torch\n"
        "from model.train.cli import train_stage\n"
        "from export.artifacts import _private_helper, evenly\n"
        "from model.train import lock_run, fit\n"
        "from service import cli\n"
        "\n"
        "def f():\n"
        "    import model.train.global_stage as stage\n"
        "    from model.nets import _internal\n"
        "    return stage._helper(torch._C), lock_run\n"
    )
    assert findings(source) == [
        "2: imports model.train.cli, not the training package's API (model.train)",
        "2: imports the command-line module model.train.cli",
        "3: imports the private name export.artifacts._private_helper",
        "4: imports model.train.fit, not in the training package's API",
        "5: imports the command-line module service.cli",
        "8: imports model.train.global_stage, not the training package's API (model.train)",
        "9: imports the private name model.nets._internal",
        "10: uses the private name stage._helper",
    ]
    assert findings("import vxp._probe\n") == ["1: imports the private module vxp._probe"]
    # the demo may extend a command's arguments; a private name stays refused; torch's privates are not the project's
    assert findings("from service import cli\nfrom service.cli import _x\n", commands_allowed=True) == [
        "2: imports the private name service.cli._x"
    ]
    assert findings("import torch\ntorch.cpu._is_avx512_bf16_supported()\n") == []


def test_the_training_package_exports_what_its_docstring_lists() -> None:
    api = _training_api()
    assert all(hasattr(model.train, name) for name in api)
    assert all(name in model.train.__doc__ for name in api)
