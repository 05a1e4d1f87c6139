"""The one-way rules between the packages, read from every import statement of the code (module level and inside
functions), and the service's own import closure at run time.

    common   -> nothing of the project         (the bottom: atomic files and locks, the host)
    service  -> common only                    (the service knows the model only through the artifact folder)
    model    -> common only                    (training does not lean on the server or the command line)
    export   -> model (not model.train)    (it loads networks through model.nets.loaders; it scores the image
                                            encoder variants with model.eval's recall, as `vxp eval` does)
    model.nets  -> model.data, config, errors   (networks do not know how they are trained or evaluated)
    model.data, model.convert, model.synth -> no networks, training or evaluation
    model.eval  -> not model.train          (it builds networks through their loaders)
    vxp (cli, demo, bench) sits on top: only it may import everything.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "model", "export", "service", "vxp")

# module prefix -> prefixes it must not import (the first matching rule, longest prefix first, applies)
FORBIDDEN: dict[str, tuple[str, ...]] = {
    "common": ("model", "export", "service", "vxp"),
    "service": ("model", "export", "vxp"),
    "model.nets": ("model.train", "model.eval", "model.convert", "model.synth", "export", "service", "vxp"),
    "model.data": ("model.nets", "model.train", "model.eval", "export", "service", "vxp"),
    "model.convert": ("model.nets", "model.train", "model.eval", "export", "service", "vxp"),
    "model.synth": ("model.nets", "model.train", "model.eval", "export", "service", "vxp"),
    "model.eval": ("model.train", "export", "service", "vxp"),
    "model": ("export", "service", "vxp"),
    "export": ("model.train", "service", "vxp"),
}


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPOSITORY).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(source: str) -> list[tuple[int, str]]:
    """(line, imported module) for every import in the source; `from a import b` counts as a.b too, since b may
    be a module."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
            found += [(node.lineno, f"{node.module}.{alias.name}") for alias in node.names]
    return found


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def violations(module: str, source: str) -> list[str]:
    rule = next((FORBIDDEN[p] for p in sorted(FORBIDDEN, key=len, reverse=True) if _within(module, p)), ())
    return [
        f"{line}: {module} imports {imported}"
        for line, imported in _imports(source)
        if any(_within(imported, bad) for bad in rule)
    ]


def test_every_package_keeps_to_its_direction() -> None:
    paths = [p for package in PACKAGES for p in sorted((REPOSITORY / package).rglob("*.py"))]
    assert len(paths) > 60
    found = [f"{p.relative_to(REPOSITORY)}:{v}" for p in paths for v in violations(_module_name(p), p.read_text())]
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


def test_the_running_service_loads_neither_model_nor_export() -> None:
    code = (
        "import sys, service.main, service.cli, service.jobs, service.encoders, service.formats\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('model', 'export', 'vxp'))\n"
        "print(','.join(bad))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPOSITORY)
    assert result.stdout.strip() == "", f"the service imported {result.stdout.strip()}"
