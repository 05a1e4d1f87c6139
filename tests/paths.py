"""Files the tests read, all inside the repository (tests/data/, each folder with its SOURCE.md)."""

from pathlib import Path

KITTI_OBJECT = Path(__file__).resolve().parent / "data" / "kitti_object"  # three real KITTI frames
OLD_RUN_CONFIG = Path(__file__).resolve().parent / "data" / "old_run" / "config.yaml"  # a run config of commit 188476d
