"""`vxp convert kitti|oxford|vivid|nuscenes|kitti360 RAW_DIR OUT_DIR`: turn a downloaded dataset into a place
dataset."""

from __future__ import annotations

import argparse
from pathlib import Path

from model.convert import kitti, kitti360, nuscenes, oxford, vivid
from model.errors import VxpError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="dataset", required=True, metavar="DATASET")

    kitti = sub.add_parser("kitti", help="KITTI Odometry (sequences/NN/, poses/NN.txt)")
    _paths(kitti, "the KITTI odometry 'dataset' folder (holds sequences/ and poses/)")
    kitti.add_argument("--sequences", nargs="+", default=None, help="sequences to convert (default: 00-10)")
    kitti.add_argument(
        "--release-origin",
        nargs=2,
        type=float,
        metavar=("EASTING", "NORTHING"),
        help="where the first camera-0 pose of sequence 00 lies in the release's UTM frame; places the "
        "release's four sequence-00 test regions (docs/reference.md#kitti-odometry)",
    )
    kitti.add_argument(
        "--regions",
        type=Path,
        help="YAML list of test boxes {sequence, name, northing, easting, half_size_m} in the poses frame",
    )

    oxford = sub.add_parser("oxford", help="Oxford RobotCar (run folders with stereo/centre, lms_front, gps/ins.csv)")
    _paths(oxford, "folder holding the run folders (e.g. 2014-05-19-13-20-57/)")
    oxford.add_argument(
        "--sdk", type=Path, help="robotcar-dataset-sdk folder with extrinsics/ and models/ (default: RAW)"
    )
    oxford.add_argument("--runs", nargs="+", default=None, help="runs to convert (default: every run folder in RAW)")

    vivid = sub.add_parser("vivid", help="ViViD++ driving bags (driving_full/{campus,city}_{day1,day2,night}.bag)")
    _paths(vivid, "the ViViD++ folder holding driving_full/ (or driving_full itself)")
    vivid.add_argument(
        "--extrinsic",
        type=Path,
        required=True,
        help="4 x 4 LiDAR-to-camera matrix (text, 4 rows) from the dataset's calibration, for the RGB camera as "
        "the converter writes it (rotated by 180 degrees: premultiply diag(-1, -1, 1, 1) if yours is for the raw "
        "image)",
    )
    vivid.add_argument("--lidar-topic", help="Ouster PointCloud2 topic (default: the bag's only PointCloud2 topic)")

    nuscenes = sub.add_parser(
        "nuscenes", help="nuScenes (v1.0-*/ tables, samples/CAM_FRONT, samples/LIDAR_TOP): OUT/<location> per location"
    )
    _paths(nuscenes, "the nuScenes folder holding the table folder (e.g. v1.0-trainval/) and samples/")
    nuscenes.add_argument(
        "--version", help="table folder in RAW, e.g. v1.0-trainval (default: the only one holding scene.json)"
    )
    nuscenes.add_argument(
        "--location",
        nargs="+",
        default=None,
        help="locations to convert, each into OUT/LOCATION (default: every location of log.json)",
    )
    nuscenes.add_argument(
        "--regions",
        type=Path,
        help="YAML list of test boxes {location, name, northing, easting, half_size_m} in the map frame "
        "(northing = map y, easting = map x)",
    )
    nuscenes.add_argument("--step-m", type=_positive, help="a sample every STEP_M metres of a log (default 5)")
    nuscenes.add_argument(
        "--positive-m", type=_positive, help="evaluation positives within POSITIVE_M metres (default 20)"
    )
    nuscenes.add_argument(
        "--yaw-rad",
        type=float,
        help="evaluation positives below this yaw difference (default 0.5 rad; 0: no limit)",
    )

    kitti360 = sub.add_parser(
        "kitti360", help="KITTI-360 (data_2d_raw, data_3d_raw, data_poses, calibration): OUT/train and OUT/eval"
    )
    _paths(kitti360, "the KITTI-360 folder holding calibration/, data_2d_raw/, data_3d_raw/ and data_poses/")
    kitti360.add_argument(
        "--train-drives",
        nargs="*",
        default=None,
        help="drives of OUT/train (default: LIP-Loc's 3 4 5 6 7 9 10; none: no OUT/train)",
    )
    kitti360.add_argument(
        "--test-drives", nargs="*", default=None, help="drives of OUT/eval (default: LIP-Loc's 0; none: no OUT/eval)"
    )
    kitti360.add_argument("--step-m", type=_positive, help="a sample every STEP_M metres of a run (default 5)")
    kitti360.add_argument(
        "--query-offset-m", type=float, help="metres into a test drive where its query run starts (default 2.5)"
    )
    kitti360.add_argument(
        "--positive-m", type=_positive, help="evaluation positives within POSITIVE_M metres (default 20)"
    )


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def _given(args: argparse.Namespace, *names: str) -> dict:
    """Keyword arguments for the options given on the command line (the converter's defaults for the others)."""
    return {name: getattr(args, name) for name in names if getattr(args, name) is not None}


def _paths(parser: argparse.ArgumentParser, raw_help: str) -> None:
    parser.add_argument("raw", type=Path, help=raw_help)
    parser.add_argument("out", type=Path, help="output place-dataset folder")


def run(args: argparse.Namespace) -> int:
    if args.dataset == "kitti":
        regions = []
        if args.release_origin is not None:
            regions += kitti.release_regions(*args.release_origin)
        if args.regions is not None:
            regions += kitti.read_regions(args.regions)
        sequences = tuple(f"{int(s):02d}" if s.isdigit() else s for s in (args.sequences or kitti.PAPER_SEQUENCES))
        if not regions:
            raise VxpError(
                "KITTI test regions unknown: pass --release-origin EASTING NORTHING (places the release's "
                "sequence-00 boxes) and/or --regions FILE (boxes in the poses frame)"
            )
        kitti.convert_kitti(args.raw, args.out, sequences, regions)
    elif args.dataset == "oxford":
        oxford.convert_oxford(args.raw, args.out, args.sdk, tuple(args.runs) if args.runs else None)
    elif args.dataset == "vivid":
        vivid.convert_vivid(args.raw, args.out, args.extrinsic, args.lidar_topic)
    elif args.dataset == "nuscenes":
        nuscenes.convert_nuscenes(
            args.raw,
            args.out,
            args.version,
            tuple(args.location) if args.location else None,
            nuscenes.read_regions(args.regions) if args.regions is not None else None,
            **_given(args, "step_m", "positive_m"),
            **({} if args.yaw_rad is None else {"yaw_rad": args.yaw_rad if args.yaw_rad > 0 else None}),
        )
    elif args.dataset == "kitti360":
        given = _given(args, "train_drives", "test_drives", "step_m", "query_offset_m", "positive_m")
        kitti360.convert_kitti360(args.raw, args.out, **given)
    return 0
