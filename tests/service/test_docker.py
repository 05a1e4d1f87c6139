"""The container files (Docker cannot run here): the compose file builds this Dockerfile, which installs the service
alone and runs it as a non-root user with a health check and the store on a volume. tests/test_base_install.py
installs what the Dockerfile copies and runs it."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

DOCKER = Path(__file__).resolve().parents[2] / "docker"


def copied_sources(dockerfile: str) -> list[str]:
    """The repository paths the Dockerfile's COPY instructions take (every argument but the destination)."""
    return [source for line in dockerfile.splitlines() if line.startswith("COPY ") for source in line.split()[1:-1]]


def test_dockerfile_runs_the_service_safely() -> None:
    text = (DOCKER / "Dockerfile").read_text()
    assert "USER vxp" in text and "HEALTHCHECK" in text and "/v1/health" in text
    assert 'VOLUME ["/store"]' in text and '"-m", "service"' in text
    assert "torch==2.13.0" in text and "whl/cpu" in text  # the CPU build, pinned like pyproject.toml


def test_dockerfile_installs_the_service_alone() -> None:
    text = (DOCKER / "Dockerfile").read_text()
    sources = copied_sources(text)
    assert {"pyproject.toml", "README.md", "service", "common"} <= set(sources)
    assert not [s for s in sources if s.split("/")[0] in ("model", "export", ".")], sources  # no training code
    # Two installs: the CPU torch, then the project with its base dependencies, which pip reads from pyproject.toml
    # (no extras, no hand-written list beside it).
    commands = "\n".join(line for line in text.splitlines() if not line.startswith("#"))
    installs = [args.strip() for args in re.findall(r"pip install ([^&\n]*)", commands)]
    assert installs == ["--index-url https://download.pytorch.org/whl/cpu torch==2.13.0", "."], installs


def test_compose_builds_the_dockerfile_with_a_store_volume() -> None:
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    service = compose["services"]["vxp"]
    assert (DOCKER / service["build"]["context"]).resolve() == DOCKER.parent  # built from the repository root
    assert service["build"]["dockerfile"] == "docker/Dockerfile"
    assert any(volume.endswith(":/store") for volume in service["volumes"]) and "vxp-store" in compose["volumes"]
    assert "VXP_ADMIN_TOKEN" in service["environment"]
