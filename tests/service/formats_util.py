"""Writers of every supported point-cloud format, for the tests (small, hand-rolled where the format is simple)."""

from __future__ import annotations

import io

import numpy as np


def las_bytes(points: np.ndarray, compress: bool = False) -> bytes:
    import laspy

    las = laspy.create(point_format=3, file_version="1.2")
    las.header.scales = [0.001, 0.001, 0.001]
    las.header.offsets = [0.0, 0.0, 0.0]
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    las.intensity = (points[:, 3] * 65535).astype(np.uint16)
    buffer = io.BytesIO()
    las.write(buffer, do_compress=compress)
    return buffer.getvalue()


def ply_bytes(points: np.ndarray, fmt: str) -> bytes:
    header = (
        f"ply\nformat {fmt} 1.0\ncomment test\nelement vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\nproperty float intensity\n"
        "element face 0\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()
    if fmt == "ascii":
        return header + "".join(" ".join(f"{v:.6f}" for v in row) + "\n" for row in points).encode()
    order = "<" if fmt == "binary_little_endian" else ">"
    return header + points.astype(order + "f4").tobytes()


def pcd_bytes(points: np.ndarray, mode: str) -> bytes:
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\n"
        f"TYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {len(points)}\nDATA {mode}\n"
    ).encode()
    if mode == "ascii":
        return header + "".join(" ".join(f"{v:.6f}" for v in row) + "\n" for row in points).encode()
    return header + points.astype("<f4").tobytes()


def npy_of(points: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, points)
    return buffer.getvalue()
