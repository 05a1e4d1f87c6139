"""`pip install vxp` is the service alone: pyproject.toml's base dependencies are what the running service needs, the
training side's are the `train` extra, and without it the other `vxp` commands say so in one line.

The slow test installs the project's wheel into a fresh virtual environment with the base dependencies only (no
extras, no system site packages): pip takes torch from /opt/wheels (find-links in pip's configuration, here and in
CI) and the rest from the package index or pip's cache; --no-compile skips byte-compiling torch's thousands of files.
It then runs the service there over the committed demo artifacts, and installs and runs what docker/Dockerfile copies.
"""

from __future__ import annotations

import importlib.metadata
import os
import re
import shutil
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import httpx
import pytest
from packaging.requirements import Requirement

from tests.repository import REPOSITORY, build_wheel, copy_files, tracked_files
from tests.service.conftest import npy_bytes, png_bytes
from tests.service.test_docker import copied_sources
from vxp import cli
from vxp.cli import TRAIN_IMPORTS

PROJECT = tomllib.loads((REPOSITORY / "pyproject.toml").read_text())["project"]
ADMIN = "base-install-admin"


def _normalized(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _distributions(requirements: list[str]) -> set[str]:
    return {_normalized(Requirement(r).name) for r in requirements}


def test_the_cli_knows_the_import_names_of_the_train_extra() -> None:
    # The message for a missing training dependency relies on TRAIN_IMPORTS naming exactly the extra's packages.
    provided_by: dict[str, set[str]] = {}  # distribution -> its top-level import names, in this (dev) environment
    for name, distributions in importlib.metadata.packages_distributions().items():
        for distribution in distributions:
            provided_by.setdefault(_normalized(distribution), set()).add(name)
    train, base = _distributions(PROJECT["optional-dependencies"]["train"]), _distributions(PROJECT["dependencies"])
    assert not [d for d in train if not provided_by[d] & TRAIN_IMPORTS], "a train package missing from TRAIN_IMPORTS"
    assert {n for d in train for n in provided_by[d]} >= TRAIN_IMPORTS, "TRAIN_IMPORTS names a package not in train"
    assert not {n for d in base for n in provided_by[d]} & TRAIN_IMPORTS, "TRAIN_IMPORTS names a base dependency"
    assert "vxp[train]" in PROJECT["optional-dependencies"]["dev"]  # ./dev.sh installs everything


@pytest.mark.parametrize("missing", ["open3d", "matplotlib.pyplot"])
def test_a_missing_training_dependency_is_one_line_naming_the_extra(missing: str, tmp_path: Path, monkeypatch,
                                                                   capsys) -> None:
    (tmp_path / "probe_command.py").write_text(f"import {missing}\n")  # a subcommand's module, as model's import
    monkeypatch.syspath_prepend(tmp_path)
    monkeypatch.setitem(cli.SUBCOMMANDS, "train", ("probe_command", "probe"))
    monkeypatch.setitem(sys.modules, missing, None)  # as if not installed: its import raises ModuleNotFoundError
    assert cli.main(["train"]) == 2
    top = missing.partition(".")[0]
    assert capsys.readouterr().err == (f"vxp train: error: this command needs the training dependencies"
                                       f" (missing {top}); install them with pip install 'vxp[train]'\n")


def test_a_missing_module_of_the_project_is_not_taken_for_the_extra(tmp_path: Path, monkeypatch) -> None:
    (tmp_path / "probe_command.py").write_text("import model.no_such_module\n")  # a bug, not an installation
    monkeypatch.syspath_prepend(tmp_path)
    monkeypatch.setitem(cli.SUBCOMMANDS, "train", ("probe_command", "probe"))
    with pytest.raises(ModuleNotFoundError, match=r"model\.no_such_module"):
        cli.main(["train"])


def _run(command: list, timeout: float = 120, **kwargs) -> subprocess.CompletedProcess:
    result = subprocess.run([str(c) for c in command], check=False, capture_output=True, text=True, timeout=timeout,
                            **kwargs)
    assert result.returncode == 0, f"{command} failed:\n{result.stderr[-3000:]}"
    return result


def _environment() -> dict[str, str]:
    """This environment without what would put the checkout or its settings in front of the installed package."""
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV") and not k.startswith("VXP_")}


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Server:
    """`python -m service` from the fresh environment, over the demo artifacts and a new store."""

    def __init__(self, python: Path, work: Path) -> None:
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = work / "server.log"
        command = [python, "-m", "service", "--artifacts", REPOSITORY / "demo" / "artifacts", "--store", work / "store",
                   "--port", self.port, "--log-level", "warning"]
        env = {**_environment(), "VXP_ADMIN_TOKEN": ADMIN, "VXP_THREADS": "1"}
        with open(self.log, "wb") as log:  # run in `work`, outside the checkout, so that the checkout is not importable
            self.process = subprocess.Popen([str(c) for c in command], cwd=work, env=env, stdout=log, stderr=log)

    def wait_ready(self, timeout: float = 120) -> None:
        deadline = time.monotonic() + timeout
        while True:
            assert self.process.poll() is None, self.log.read_text()[-3000:]
            try:
                if httpx.get(f"{self.url}/v1/ready", timeout=2).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "the service did not become ready:\n" + self.log.read_text()[-3000:]
            time.sleep(0.2)

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


def _check_service(python: Path, work: Path) -> None:
    work.mkdir()
    server = Server(python, work)
    try:
        server.wait_ready()
        with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {ADMIN}"}, timeout=60) as client:
            created = client.post("/v1/maps", json={"name": "town", "modality": "cloud"})
            assert created.status_code == 201, created.text
            added = client.post("/v1/maps/town/places", files={"file": ("scan.npy", npy_bytes(0))},
                                data={"northing": 10.0, "easting": 20.0})  # encoded by the TorchScript cloud encoder
            assert added.status_code == 201, added.text
            query = client.post("/v1/maps/town/query", files={"file": ("camera.png", png_bytes(0, (320, 240)))},
                                data={"k": 1})  # encoded by the ONNX image encoder: a 2D-3D query
            assert query.status_code == 200, query.text
            assert [r["place"]["northing"] for r in query.json()["results"]] == [10.0]
    finally:
        server.stop()


@pytest.mark.slow
def test_the_base_install_serves_and_sends_training_commands_to_the_extra(tmp_path: Path) -> None:
    tracked = tracked_files()
    wheel = build_wheel(copy_files(tracked, tmp_path / "source"), tmp_path)
    venv = tmp_path / "venv"
    python, vxp = venv / "bin" / "python", venv / "bin" / "vxp"
    try:
        _run([sys.executable, "-m", "venv", venv])
        _run([python, "-m", "pip", "install", "-q", "--no-compile", wheel], timeout=600, env=_environment())
        find = f"import importlib.util; print([n for n in {sorted(TRAIN_IMPORTS)} if importlib.util.find_spec(n)])"
        present = _run([python, "-c", find], cwd=tmp_path, env=_environment()).stdout.strip()
        assert present == "[]", f"the base install has training dependencies: {present}"
        fast = "import importlib.util; print([n for n in ('httptools', 'uvloop') if importlib.util.find_spec(n)])"
        present = _run([python, "-c", fast], cwd=tmp_path, env=_environment()).stdout.strip()
        assert present == "['httptools', 'uvloop']", f"uvicorn would fall back to h11 and asyncio: {present}"

        _check_service(python, tmp_path / "base-run")
        _run([vxp, "serve", "--openapi", tmp_path / "openapi.json"], cwd=tmp_path, env=_environment())

        train = subprocess.run([vxp, "train", "all", "--run", tmp_path / "run"], check=False, capture_output=True,
                               text=True, timeout=60, cwd=tmp_path, env=_environment())
        assert train.returncode == 2 and train.stdout == "", train
        assert train.stderr.count("\n") == 1 and "install them with pip install 'vxp[train]'" in train.stderr, train

        # What docker/Dockerfile copies installs (`pip install .`; the dependencies are already there) and serves
        # without the training package.
        copied = copied_sources((REPOSITORY / "docker" / "Dockerfile").read_text())
        image = copy_files([f for f in tracked if any(f == s or f.startswith(s + "/") for s in copied)],
                           tmp_path / "image")
        image_wheel = build_wheel(image, tmp_path / "image-wheel")
        _run([python, "-m", "pip", "install", "-q", "--no-deps", "--force-reinstall", image_wheel], env=_environment())
        missing = _run([python, "-c", "import importlib.util; print(importlib.util.find_spec('model'))"],
                       cwd=tmp_path, env=_environment()).stdout.strip()
        assert missing == "None", f"the image's install has the training package: {missing}"
        _check_service(python, tmp_path / "image-run")
    finally:
        shutil.rmtree(venv, ignore_errors=True)  # 1.2 GB
