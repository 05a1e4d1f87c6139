"""The container files (Docker cannot run here): the compose file builds this Dockerfile, which runs the service as
a non-root user with a health check and the store on a volume."""

from __future__ import annotations

from pathlib import Path

import yaml

DOCKER = Path(__file__).resolve().parents[2] / "docker"


def test_dockerfile_runs_the_service_safely() -> None:
    text = (DOCKER / "Dockerfile").read_text()
    assert "USER vxp" in text and "HEALTHCHECK" in text and "/v1/health" in text
    assert 'VOLUME ["/store"]' in text and '"-m", "service"' in text
    assert "torch==2.13.0" in text and "whl/cpu" in text  # the CPU build, pinned like pyproject.toml


def test_compose_builds_the_dockerfile_with_a_store_volume() -> None:
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    service = compose["services"]["vxp"]
    assert (DOCKER / service["build"]["context"]).resolve() == DOCKER.parent  # built from the repository root
    assert service["build"]["dockerfile"] == "docker/Dockerfile"
    assert any(volume.endswith(":/store") for volume in service["volumes"]) and "vxp-store" in compose["volumes"]
    assert "VXP_ADMIN_TOKEN" in service["environment"]
