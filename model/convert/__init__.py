"""Converters from the paper's real datasets (KITTI Odometry, Oxford RobotCar, ViViD++) to the place-dataset format.

Each converter reads a download in the dataset's own layout and file formats, applies the paper's protocol
(split, test regions, sampling, positive thresholds, as in the authors' release)
and writes through `model.data.format`. `vxp convert kitti|oxford|vivid RAW_DIR OUT_DIR` is the entry point.
"""
