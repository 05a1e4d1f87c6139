"""Place-dataset format: round trip, lazy loading, and one test per kind of bad input."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from model.data.format import (
    Calibration,
    Header,
    Region,
    Sample,
    Thresholds,
    load_cloud,
    load_image,
    read_dataset,
    save_cloud,
    write_dataset,
)
from model.errors import DatasetError

LIDAR_TO_CAMERA = ((0.0, -1.0, 0.0, 0.1), (0.0, 0.0, -1.0, -0.3), (1.0, 0.0, 0.0, -0.8), (0.0, 0.0, 0.0, 1.0))


def make_header(runs=("r0", "r1")) -> Header:
    return Header(
        name="unit",
        calibration=Calibration(64, 48, 0.6, 0.8, 0.5, 0.5, LIDAR_TO_CAMERA),
        train=Thresholds(positive_m=10, negative_m=25, yaw_rad=0.5),
        eval=Thresholds(positive_m=20, yaw_rad=0.5, min_time_gap_s=10.0),
        test_regions=(Region("box", -1.0, 6.0, -1.0, 1.0),),
        runs=tuple(runs),
    )


@pytest.fixture
def dataset_dir(tmp_path: Path) -> Path:
    rng = np.random.default_rng(0)
    samples = []
    for r, run in enumerate(("r0", "r1")):
        for i in range(4):
            image = tmp_path / "runs" / run / "images" / f"{i:04d}.png"
            image.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(image)
            cloud = tmp_path / "runs" / run / "clouds" / f"{i:04d}.bin"
            save_cloud(cloud, rng.normal(size=(20, 4)).astype(np.float32))
            samples.append(Sample(run, 1_000_000 * i + r, 5.0 * i, 0.3 * r, 0.1, 0.05 * i, image, cloud, "day"))
    write_dataset(tmp_path, make_header(), samples)
    return tmp_path


def rewrite(path: Path, old: str, new: str, count: int = 1) -> None:
    text = path.read_text()
    assert old in text, f"{old!r} not in {path}"
    path.write_text(text.replace(old, new, count))


def assert_error(root: Path, pattern: str) -> str:
    with pytest.raises(DatasetError) as info:
        read_dataset(root)
    message = str(info.value)
    assert re.search(pattern, message), message
    return message


# ------------------------------------------------------------------------------------------------ happy path


def test_round_trip_keeps_every_field(dataset_dir: Path, tmp_path_factory) -> None:
    ds = read_dataset(dataset_dir)
    assert ds.header == make_header()
    assert len(ds) == 8 and ds.runs == ("r0", "r1")
    assert [s.id for s in ds.samples][:2] == ["r0/0", "r0/1000000"]
    # Write what was read into a second folder (same files): the CSVs and header read back equal.
    again = tmp_path_factory.mktemp("copy")
    for s in ds.samples:
        for src in (s.image, s.cloud):
            dst = again / src.relative_to(dataset_dir)
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.write_bytes(src.read_bytes())
    moved = [
        Sample(**{**s.__dict__, "image": again / s.image.relative_to(dataset_dir),
                  "cloud": again / s.cloud.relative_to(dataset_dir)})
        for s in ds.samples
    ]
    write_dataset(again, ds.header, moved)
    ds2 = read_dataset(again)
    assert ds2.header == ds.header
    assert [(s.id, s.northing, s.easting, s.height, s.yaw, s.condition) for s in ds2.samples] == [
        (s.id, s.northing, s.easting, s.height, s.yaw, s.condition) for s in ds.samples
    ]
    assert (again / "runs/r0/samples.csv").read_text() == (dataset_dir / "runs/r0/samples.csv").read_text()


def test_loading_is_lazy_and_decodes_files(dataset_dir: Path) -> None:
    ds = read_dataset(dataset_dir)
    # A corrupt image does not stop reading the dataset; it fails only when that image is loaded.
    ds.samples[0].image.write_bytes(b"not a png")
    ds = read_dataset(dataset_dir)
    with pytest.raises(DatasetError, match="cannot read image"):
        load_image(ds.samples[0].image)
    image = load_image(ds.samples[1].image)
    assert image.shape == (48, 64, 3) and image.dtype == np.uint8
    cloud = load_cloud(ds.samples[1].cloud)
    assert cloud.shape == (20, 4) and cloud.dtype == np.float32


def test_npy_clouds_with_three_columns_get_zero_intensity(tmp_path: Path) -> None:
    path = tmp_path / "c.npy"
    np.save(path, np.ones((5, 3), np.float64))
    cloud = load_cloud(path)
    assert cloud.shape == (5, 4) and cloud.dtype == np.float32 and not cloud[:, 3].any()


def test_calibration_projects_a_point_on_the_optical_axis_to_the_principal_point() -> None:
    cal = make_header().calibration
    # LiDAR point 10 m ahead: camera frame (0.1 - 0, -0.3, 10 - 0.8); project by hand.
    uv, depth, inside = cal.project(np.array([[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0]]))
    assert depth[0] == pytest.approx(9.2)
    assert uv[0, 0] == pytest.approx(0.6 * 64 * 0.1 / 9.2 + 32)
    assert uv[0, 1] == pytest.approx(0.8 * 48 * -0.3 / 9.2 + 24)
    assert inside.tolist() == [True, False]


# ------------------------------------------------------------------------------------------------ header errors


def test_missing_header(tmp_path: Path) -> None:
    assert_error(tmp_path, r"dataset\.yaml: missing")


def test_invalid_yaml_names_the_line(dataset_dir: Path) -> None:
    (dataset_dir / "dataset.yaml").write_text("name: x\ncalibration: [1, 2\nruns: []\n")
    assert_error(dataset_dir, r"dataset\.yaml:\d+: invalid YAML")


def test_wrong_format_version(dataset_dir: Path) -> None:
    rewrite(dataset_dir / "dataset.yaml", "vxp-place-dataset/1", "vxp-place-dataset/9")
    assert_error(dataset_dir, r"dataset\.yaml:1: format: expected 'vxp-place-dataset/1'")


def test_missing_key_names_its_path(dataset_dir: Path) -> None:
    rewrite(dataset_dir / "dataset.yaml", "  fx: 0.6\n", "")
    assert_error(dataset_dir, r"calibration\.fx: missing")


def test_bad_number_in_header_names_the_line(dataset_dir: Path) -> None:
    header = dataset_dir / "dataset.yaml"
    line = header.read_text().splitlines().index("  fy: 0.8") + 1
    rewrite(header, "  fy: 0.8", "  fy: fast")
    assert_error(dataset_dir, rf"dataset\.yaml:{line}: calibration\.fy: expected a finite number, got 'fast'")


def test_wrong_matrix_shape(dataset_dir: Path) -> None:
    rewrite(dataset_dir / "dataset.yaml", "  - [0.0, 0.0, 0.0, 1.0]\n", "")
    assert_error(dataset_dir, r"calibration\.lidar_to_camera: expected a 4 x 4 matrix, got 3 x")


def test_matrix_that_is_not_rigid(dataset_dir: Path) -> None:
    rewrite(dataset_dir / "dataset.yaml", "[1.0, 0.0, 0.0, -0.8]", "[2.0, 0.0, 0.0, -0.8]")
    assert_error(dataset_dir, r"lidar_to_camera: not a rigid transform")


def test_bad_image_size(dataset_dir: Path) -> None:
    rewrite(dataset_dir / "dataset.yaml", "image_size: [64, 48]", "image_size: [64]")
    assert_error(dataset_dir, r"calibration\.image_size: expected \[width, height\]")


def test_inverted_test_region(dataset_dir: Path) -> None:
    rewrite(dataset_dir / "dataset.yaml", "northing_max: 6.0", "northing_max: -6.0")
    assert_error(dataset_dir, r"test_regions\.0: each _min must be below its _max")


def test_eval_pairs_round_trip_and_must_name_two_listed_runs(dataset_dir: Path) -> None:
    header = dataset_dir / "dataset.yaml"
    header.write_text(header.read_text() + "eval_pairs:\n- [r1, r0]\n")
    assert read_dataset(dataset_dir).header.eval_pairs == (("r1", "r0"),)
    rewrite(header, "- [r1, r0]", "- [r1, r9]")
    assert_error(dataset_dir, r"eval_pairs\.0: expected \[query_run, database_run\] of two different listed runs")


def test_duplicate_run(dataset_dir: Path) -> None:
    rewrite(dataset_dir / "dataset.yaml", "runs: [r0, r1]", "runs: [r0, r0]")
    assert_error(dataset_dir, r"runs: duplicate run 'r0'")


# ------------------------------------------------------------------------------------------------ sample errors


def test_missing_samples_file(dataset_dir: Path) -> None:
    (dataset_dir / "runs/r1/samples.csv").unlink()
    assert_error(dataset_dir, r"runs/r1/samples\.csv: samples file of run 'r1' is missing")


def test_missing_column(dataset_dir: Path) -> None:
    rewrite(dataset_dir / "runs/r0/samples.csv", "height,", "")
    assert_error(dataset_dir, r"samples\.csv:1: missing column\(s\) height")


def test_unknown_column(dataset_dir: Path) -> None:
    rewrite(dataset_dir / "runs/r0/samples.csv", ",condition\n", ",weather\n")
    assert_error(dataset_dir, r"samples\.csv:1: unknown column\(s\) weather")


def test_bad_number_names_file_line_and_column(dataset_dir: Path) -> None:
    rewrite(dataset_dir / "runs/r0/samples.csv", "r0,2000000,10.0", "r0,2000000,ten")
    assert_error(dataset_dir, r"runs/r0/samples\.csv:4: column 'northing': 'ten' is not a number")


def test_non_finite_number(dataset_dir: Path) -> None:
    rewrite(dataset_dir / "runs/r0/samples.csv", "r0,2000000,10.0", "r0,2000000,nan")
    assert_error(dataset_dir, r"samples\.csv:4: column 'northing': 'nan' is not finite")


def test_bad_timestamp(dataset_dir: Path) -> None:
    rewrite(dataset_dir / "runs/r0/samples.csv", "r0,2000000,", "r0,2.5e6,")
    assert_error(dataset_dir, r"samples\.csv:4: column 'timestamp_us': '2\.5e6' is not an integer")


def test_duplicate_sample_id(dataset_dir: Path) -> None:
    rewrite(dataset_dir / "runs/r0/samples.csv", "r0,2000000,", "r0,1000000,")
    assert_error(dataset_dir, r"samples\.csv:4: duplicate sample id r0/1000000 \(first on line 3\)")


def test_missing_file(dataset_dir: Path) -> None:
    (dataset_dir / "runs/r1/clouds/0002.bin").unlink()
    assert_error(dataset_dir, r"runs/r1/samples\.csv:4: column 'cloud': file 'clouds/0002\.bin' does not exist")


def test_wrong_file_kind(dataset_dir: Path) -> None:
    rewrite(dataset_dir / "runs/r0/samples.csv", "images/0001.png", "images/0001.gif")
    assert_error(dataset_dir, r"samples\.csv:3: column 'image': 'images/0001\.gif' must end in one of")


def test_sample_in_the_wrong_run(dataset_dir: Path) -> None:
    rewrite(dataset_dir / "runs/r1/samples.csv", "\nr1,1,", "\nr0,1,")
    assert_error(dataset_dir, r"runs/r1/samples\.csv:2: run 'r0' does not match its folder's run 'r1'")


def test_wrong_field_count(dataset_dir: Path) -> None:
    rewrite(dataset_dir / "runs/r0/samples.csv", ",day\n", "\n")
    assert_error(dataset_dir, r"samples\.csv:2: expected 9 fields, got 8")


def test_empty_run(dataset_dir: Path) -> None:
    csv = dataset_dir / "runs/r1/samples.csv"
    csv.write_text(csv.read_text().splitlines()[0] + "\n")
    assert_error(dataset_dir, r"run 'r1' has no samples")


def test_cloud_of_wrong_byte_size(tmp_path: Path) -> None:
    path = tmp_path / "bad.bin"
    path.write_bytes(b"\0" * 20)
    with pytest.raises(DatasetError, match="not a multiple of 16"):
        load_cloud(path)
