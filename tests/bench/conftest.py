"""The benchmark drivers' tests use the export of the tiny trained run, as tests/export does."""

from tests.export.conftest import artifacts  # noqa: F401  (a fixture, registered by being imported here)
