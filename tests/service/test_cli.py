"""`vxp serve` / `python -m service` refuse bad artifact folders and settings with one line and exit 2."""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import uvicorn

from service.cli import add_arguments, build_settings, main
from service.errors import ConfigError
from service.server import BoundedHttpTools
from service.settings import Settings
from service.store import Store


def serve(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service", *args], capture_output=True, text=True, timeout=60,
                          check=False)


@pytest.fixture
def environ(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    """No VXP_* variables but those a test sets."""
    for name in [name for name in os.environ if name.startswith("VXP_")]:
        monkeypatch.delenv(name)
    return monkeypatch


def test_missing_artifact_folder_is_one_line(tmp_path: Path) -> None:
    result = serve("--artifacts", str(tmp_path / "none"), "--store", str(tmp_path / "store"))
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "manifest.json does not exist" in result.stderr


def test_modified_artifacts_are_refused(artifacts: Path, tmp_path: Path) -> None:
    copy = tmp_path / "artifacts"
    shutil.copytree(artifacts, copy)
    with open(copy / "cloud_encoder.pt", "ab") as handle:
        handle.write(b"tampered")
    result = serve("--artifacts", str(copy), "--store", str(tmp_path / "store"))
    assert result.returncode == 2 and "modified after export" in result.stderr


def test_settings_come_from_the_environment() -> None:
    settings = Settings.from_env(
        {"VXP_ARTIFACTS": "a", "VXP_STORE": "s", "VXP_MAX_POINTS": "10", "VXP_READ_TOKEN": "r"}
    )
    assert (settings.artifacts, settings.max_points, settings.read_token, settings.admin_token) == (
        Path("a"), 10, "r", None)
    with pytest.raises(ConfigError, match="VXP_MAX_POINTS"):
        Settings.from_env({"VXP_ARTIFACTS": "a", "VXP_STORE": "s", "VXP_MAX_POINTS": "many"})
    with pytest.raises(ConfigError, match="VXP_STORE"):
        Settings.from_env({"VXP_ARTIFACTS": "a"})


def test_openapi_spec_is_written_without_artifacts(tmp_path: Path) -> None:
    import json

    from service.cli import openapi_spec

    result = serve("--openapi", str(tmp_path / "spec.json"))
    assert result.returncode == 0, result.stderr
    assert json.loads((tmp_path / "spec.json").read_text()) == openapi_spec()
    unwritable = serve("--openapi", str(tmp_path / "no" / "such" / "spec.json"))
    assert unwritable.returncode == 2 and "cannot write" in unwritable.stderr and "Traceback" not in unwritable.stderr


def test_a_store_in_use_is_one_line(artifacts: Path, tmp_path: Path) -> None:
    store = Store(tmp_path / "store")  # this process holds the store's lock, as a running service would
    try:
        result = serve("--artifacts", str(artifacts), "--store", str(tmp_path / "store"))
    finally:
        store.close()
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0
    assert f"in use by another VXP service (pid {os.getpid()})" in result.stderr


def free_port() -> int:
    with socket.create_server(("127.0.0.1", 0)) as probe:
        return probe.getsockname()[1]


def test_options_reach_the_app_settings_without_touching_the_environment(
    artifacts: Path, tmp_path: Path, environ: pytest.MonkeyPatch
) -> None:
    served: dict = {}

    def run(server: uvicorn.Server, sockets: list[socket.socket]) -> None:
        served.update(config=server.config, bound=[s.getsockname() for s in sockets])
        server.started = True

    environ.setattr(uvicorn.Server, "run", run)
    environ.setenv("VXP_STORE", str(tmp_path / "from-env"))  # --store wins
    environ.setenv("VXP_MAX_POINTS", "10")  # no option: the variable counts
    before = dict(os.environ)
    port = free_port()
    assert main(["--artifacts", str(artifacts), "--store", str(tmp_path / "store"), "--port", str(port)]) == 0
    assert dict(os.environ) == before
    config = served["config"]
    settings = config.app.state.settings
    assert (settings.artifacts, settings.store, settings.max_points) == (artifacts, tmp_path / "store", 10)
    assert served["bound"] == [("127.0.0.1", port)]  # the socket the service answers on, bound before it started
    assert (config.host, config.port, config.log_level) == ("127.0.0.1", port, "info")
    assert (config.http, config.loop) == (BoundedHttpTools, "auto")  # httptools, with a bound on the headers
    assert main(["--artifacts", str(artifacts), "--store", str(tmp_path / "store"), "--port", str(port), "--http",
                 "h11", "--loop", "asyncio"]) == 0
    assert (served["config"].http, served["config"].loop) == ("h11", "asyncio")


def test_a_port_in_use_is_one_line_before_the_artifacts_are_read(tmp_path: Path) -> None:
    """The port is taken before anything else is checked or loaded: a missing artifact folder is not even reached."""
    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        result = serve("--artifacts", str(tmp_path / "none"), "--store", str(tmp_path / "store"), "--port", str(port))
    assert result.returncode == 2, result.stderr
    line = f"vxp serve: error: cannot listen on 127.0.0.1:{port}: "  # then the system's words (Address already in use)
    assert result.stderr.startswith(line) and result.stderr.count("\n") == 1 and "in use" in result.stderr


def test_threads_default_to_the_cores_this_process_may_use() -> None:
    """More intra-op threads than cores stalls a lone query's parallel regions (benchmarks/service-load.md)."""
    settings = Settings.from_env({"VXP_ARTIFACTS": "a", "VXP_STORE": "s", "VXP_THREADS": ""})
    assert settings.threads == len(os.sched_getaffinity(0))
    assert Settings.from_env({"VXP_ARTIFACTS": "a", "VXP_STORE": "s", "VXP_THREADS": "3"}).threads == 3


@pytest.mark.parametrize(("given", "expected"), [(None, "PASSIVE"), ("ACTIVE", "ACTIVE")])
def test_openmp_threads_sleep_when_idle_unless_told_otherwise(given: str | None, expected: str) -> None:
    """The service sets OpenMP's wait policy before faiss or torch load libgomp (which reads it once, at load)."""
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    env |= {"OMP_WAIT_POLICY": given} if given else {}
    code = ("import sys, service.main, os; assert 'faiss' in sys.modules;"
            " print(os.environ['OMP_WAIT_POLICY'])")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == expected


def test_options_take_the_place_of_their_variables() -> None:
    environ = {"VXP_ARTIFACTS": "env-a", "VXP_STORE": "env-s", "VXP_SEED_MAP": "env-map", "VXP_THREADS": "2"}
    given = build_settings({"artifacts": Path("opt-a"), "store": None, "seed_map": "opt-map"}, environ)
    assert (given.artifacts, given.store, given.seed_map, given.threads) == (Path("opt-a"), Path("env-s"), "opt-map", 2)
    # `vxp serve` always gives --seed-map and --seed-modality (they have defaults), so VXP_SEED_MAP and
    # VXP_SEED_MODALITY never count there
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    parsed = build_settings(vars(parser.parse_args([])), {**environ, "VXP_SEED_MODALITY": "image"})
    assert (parsed.artifacts, parsed.seed_map, parsed.seed_modality) == (Path("env-a"), "demo", "cloud")


@pytest.mark.parametrize(("variables", "message"), [
    ({}, "vxp serve: error: VXP_ARTIFACTS is not set: give the artifacts folder (vxp serve --artifacts DIR)"),
    ({"VXP_ARTIFACTS": "a", "VXP_MAX_POINTS": "many"}, "vxp serve: error: VXP_MAX_POINTS='many' is not a int"),
])
def test_a_bad_setting_is_one_line_naming_it(
    variables: dict[str, str], message: str, tmp_path: Path, environ: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str]
) -> None:
    for name, value in variables.items():
        environ.setenv(name, value)
    before = dict(os.environ)
    assert main(["--store", str(tmp_path / "store")]) == 2
    assert capsys.readouterr().err == message + "\n"
    assert dict(os.environ) == before
