"""The synthetic town's static world: a street grid, blocks of buildings, street furniture, as one triangle soup.

World frame: x east, y north, z up, metres; the ground (road level) is z = 0 and blocks (pavements, lots) are
raised by a kerb. Streets run north-south at `street_x` and east-west at `street_y`; the route is driven on this
grid, and one row of blocks lies beyond the outer streets so that every street is built up on both sides.
Each triangle carries a `SURFACE_DTYPE` record (model/synth/materials.py) that gives its procedural albedo.
Some blocks reuse the generator seed of another block, so the town has look-alike stretches as well as
landmarks (towers, parks).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from itertools import pairwise

import numpy as np

from model.synth.materials import (
    CAR,
    FACADE,
    FENCE,
    FOLIAGE,
    GLASS,
    LAMP,
    METAL,
    PAVEMENT,
    PLAIN,
    ROAD,
    ROOF,
    SIGN,
    SURFACE_DTYPE,
    TRUNK,
    WALL,
    StreetLayout,
)

KERB_M = 0.15
PAVEMENT_M = 3.0
FACADE_COLOURS = np.array(
    [
        [0.55, 0.27, 0.2],  # red brick
        [0.75, 0.68, 0.55],  # sandstone
        [0.82, 0.8, 0.75],  # white render
        [0.5, 0.5, 0.52],  # concrete
        [0.78, 0.66, 0.35],  # ochre
        [0.42, 0.5, 0.58],  # blue-grey
        [0.62, 0.45, 0.38],  # terracotta
        [0.35, 0.3, 0.28],  # dark brick
        [0.6, 0.7, 0.6],  # pale green
        [0.85, 0.6, 0.6],  # pink
    ]
)
ROOF_COLOURS = np.array([[0.25, 0.25, 0.27], [0.4, 0.2, 0.15], [0.35, 0.33, 0.3], [0.2, 0.22, 0.25]])
ACCENT_COLOURS = np.array(
    [[0.8, 0.1, 0.1], [0.1, 0.3, 0.8], [0.1, 0.6, 0.2], [0.9, 0.7, 0.1], [0.6, 0.2, 0.6], [0.2, 0.2, 0.2]]
)
CAR_COLOURS = np.array(
    [
        [0.8, 0.8, 0.82],
        [0.1, 0.1, 0.12],
        [0.6, 0.05, 0.05],
        [0.1, 0.2, 0.5],
        [0.45, 0.45, 0.47],
        [0.85, 0.85, 0.8],
        [0.2, 0.35, 0.2],
    ]
)


@dataclass(frozen=True)
class TownSpec:
    """Size and character of the town."""

    n_streets_x: int = 5  # north-south streets of the route grid
    n_streets_y: int = 4  # east-west streets
    block_min_m: float = 45.0
    block_max_m: float = 80.0
    outer_block_m: float = 35.0
    road_half_width_m: float = 6.5
    park_share: float = 0.1
    lookalike_share: float = 0.3  # share of blocks that copy another block's buildings
    towers: int = 2


@dataclass
class World:
    layout: StreetLayout
    vertices: np.ndarray  # V x 3 float32
    triangles: np.ndarray  # T x 3 int32
    records: np.ndarray  # T, SURFACE_DTYPE
    lamps: np.ndarray  # L x 3 street-lamp light positions
    parking_slots: np.ndarray  # S x 3: x, y, 0 car along x / 1 along y


def record(mat: int, color: np.ndarray | list[float], key: int = 0, **fields: object) -> np.ndarray:
    rec = np.zeros((), SURFACE_DTYPE)
    rec["mat"], rec["color"], rec["key"] = mat, color, key
    for name, value in fields.items():
        rec[name] = value
    return rec


class MeshBuilder:
    """Accumulates triangles with one surface record each."""

    def __init__(self) -> None:
        self._vertices: list[np.ndarray] = []
        self._triangles: list[np.ndarray] = []
        self._records: list[np.ndarray] = []
        self._count = 0

    def mesh(self, vertices: np.ndarray, triangles: np.ndarray, rec: np.ndarray) -> None:
        self._vertices.append(np.asarray(vertices, np.float64))
        self._triangles.append(np.asarray(triangles, np.int64) + self._count)
        self._records.append(np.repeat(rec[None], len(triangles)))
        self._count += len(vertices)

    def quad(self, corners: np.ndarray, normal: np.ndarray, rec: np.ndarray) -> None:
        """A planar quad, wound counter-clockwise seen from the side `normal` points to."""
        tris = np.array([[0, 1, 2], [0, 2, 3]])
        if np.cross(corners[1] - corners[0], corners[2] - corners[0]) @ normal < 0:
            tris = tris[:, ::-1]
        self.mesh(corners, tris, rec)

    def box(self, lo: np.ndarray, hi: np.ndarray, side: np.ndarray, top: np.ndarray | None = None) -> None:
        """Axis-aligned box; each side face gets its own facade frame (origin, axis, width, base and top)."""
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        top = side if top is None else top
        self.quad(np.array([[x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]]), np.array([0, 0, 1.0]), top)
        self.quad(np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0]]), np.array([0, 0, -1.0]), top)
        # (outward normal, start corner, end corner): the frame axis runs from start to end.
        faces = (
            ((0, -1), (x0, y0), (x1, y0)),
            ((1, 0), (x1, y0), (x1, y1)),
            ((0, 1), (x1, y1), (x0, y1)),
            ((-1, 0), (x0, y1), (x0, y0)),
        )
        for normal, start, end in faces:
            a, b = np.array(start, float), np.array(end, float)
            width = float(np.linalg.norm(b - a))
            rec = side.copy()
            rec["origin"], rec["axis"], rec["width"] = a, (b - a) / max(width, 1e-9), width
            rec["base_z"], rec["top_z"] = z0, z1
            corners = np.array([[*a, z0], [*b, z0], [*b, z1], [*a, z1]])
            self.quad(corners, np.array([*normal, 0.0]), rec)

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self._triangles:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros(0, SURFACE_DTYPE)
        return (
            np.concatenate(self._vertices).astype(np.float32),
            np.concatenate(self._triangles).astype(np.int32),
            np.concatenate(self._records),
        )


@lru_cache(maxsize=1)
def _icosphere() -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere, one subdivision (80 faces): the crown of a tree."""
    t = (1 + 5**0.5) / 2
    v = [
        [-1, t, 0],
        [1, t, 0],
        [-1, -t, 0],
        [1, -t, 0],
        [0, -1, t],
        [0, 1, t],
        [0, -1, -t],
        [0, 1, -t],
        [t, 0, -1],
        [t, 0, 1],
        [-t, 0, -1],
        [-t, 0, 1],
    ]
    f = [
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ]
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    faces = []
    midpoint: dict[tuple[int, int], int] = {}

    def mid(i: int, j: int) -> int:
        key = (min(i, j), max(i, j))
        if key not in midpoint:
            m = verts[i] + verts[j]
            verts.append(m / np.linalg.norm(m))
            midpoint[key] = len(verts) - 1
        return midpoint[key]

    for a, b, c in f:
        ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
        faces += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
    return np.array(verts), np.array(faces)


# ------------------------------------------------------------------------------------------- street furniture


def add_tree(b: MeshBuilder, x: float, y: float, z: float, rng: np.random.Generator, key: int) -> None:
    trunk_h = rng.uniform(1.8, 3.0)
    b.box(
        np.array([x - 0.15, y - 0.15, z]),
        np.array([x + 0.15, y + 0.15, z + trunk_h + 0.5]),
        record(TRUNK, [0.3, 0.22, 0.15], key),
    )
    verts, faces = _icosphere()
    radius = rng.uniform(1.8, 3.2)
    scale = np.array([radius, radius, radius * rng.uniform(0.8, 1.3)])
    bumpy = verts * (1 + 0.15 * rng.uniform(-1, 1, (len(verts), 1)))
    centre = np.array([x, y, z + trunk_h + scale[2] * 0.8])
    b.mesh(bumpy * scale + centre, faces, record(FOLIAGE, rng.uniform(0.85, 1.15, 3), key))


def add_lamp(b: MeshBuilder, base: np.ndarray, towards_road: np.ndarray, key: int) -> np.ndarray:
    """Pole, arm and head; returns the light position."""
    z = base[2]
    b.box(base + np.array([-0.08, -0.08, 0]), base + np.array([0.08, 0.08, 6.2]), record(METAL, [0.3, 0.32, 0.33], key))
    tip = base[:2] + towards_road * 1.6
    lo, hi = np.minimum(base[:2], tip), np.maximum(base[:2], tip)
    b.box(
        np.array([lo[0] - 0.05, lo[1] - 0.05, z + 6.05]),
        np.array([hi[0] + 0.05, hi[1] + 0.05, z + 6.2]),
        record(METAL, [0.3, 0.32, 0.33], key),
    )
    b.box(
        np.array([tip[0] - 0.3, tip[1] - 0.3, z + 5.85]),
        np.array([tip[0] + 0.3, tip[1] + 0.3, z + 6.05]),
        record(LAMP, [0.8, 0.8, 0.75], key),
    )
    return np.array([tip[0], tip[1], z + 5.7])


def add_sign(b: MeshBuilder, base: np.ndarray, facing_axis: int, rng: np.random.Generator, key: int) -> None:
    b.box(base + np.array([-0.04, -0.04, 0]), base + np.array([0.04, 0.04, 2.6]), record(METAL, [0.5, 0.5, 0.5], key))
    half = np.array([0.35, 0.35])
    half[facing_axis] = 0.03
    colour = [[0.8, 0.1, 0.1], [0.1, 0.25, 0.75], [0.9, 0.9, 0.9], [0.95, 0.75, 0.1]][rng.integers(4)]
    b.box(
        np.array([base[0] - half[0], base[1] - half[1], base[2] + 2.0]),
        np.array([base[0] + half[0], base[1] + half[1], base[2] + 2.7]),
        record(SIGN, colour, key),
    )


def add_car(b: MeshBuilder, x: float, y: float, along_y: bool, colour: np.ndarray, key: int) -> None:
    def box(
        length: tuple[float, float],
        width: float,
        z: tuple[float, float],
        rec: np.ndarray,
        top: np.ndarray | None = None,
    ) -> None:
        l0, l1 = length
        lo, hi = np.array([x + l0, y - width / 2, z[0]]), np.array([x + l1, y + width / 2, z[1]])
        if along_y:
            lo, hi = np.array([x - width / 2, y + l0, z[0]]), np.array([x + width / 2, y + l1, z[1]])
        b.box(lo, hi, rec, top)

    box((-2.15, 2.15), 1.8, (0.3, 1.0), record(CAR, colour, key))
    box((-1.4, 0.8), 1.6, (1.0, 1.45), record(GLASS, [0.05, 0.06, 0.08], key), record(CAR, colour, key))
    for lo, hi in ((-1.6, -1.0), (1.0, 1.6)):
        box((lo, hi), 1.7, (0.0, 0.3), record(PLAIN, [0.05, 0.05, 0.05], key))


# ------------------------------------------------------------------------------------------------ blocks


def _intervals(rng: np.random.Generator, n: int, spec: TownSpec) -> tuple[np.ndarray, list[tuple[float, float]]]:
    """Street centre coordinates and the block intervals between (and beyond) them along one axis."""
    hw = spec.road_half_width_m
    widths = rng.uniform(spec.block_min_m, spec.block_max_m, n - 1)
    streets = np.concatenate([[0.0], np.cumsum(widths + 2 * hw)])
    blocks = [(streets[0] - hw - spec.outer_block_m, streets[0] - hw)]
    blocks += [(streets[i] + hw, streets[i + 1] - hw) for i in range(n - 1)]
    blocks.append((streets[-1] + hw, streets[-1] + hw + spec.outer_block_m))
    return streets, blocks


def _building(b: MeshBuilder, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator, key: int, floors: int) -> None:
    floor_h = rng.uniform(2.9, 3.6)
    top = lo[2] + floors * floor_h + rng.uniform(0.3, 1.0)
    side = record(
        FACADE,
        FACADE_COLOURS[rng.integers(len(FACADE_COLOURS))] * rng.uniform(0.85, 1.1),
        key,
        floor_h=floor_h,
        win_spacing=rng.uniform(2.2, 4.0),
        win_w=rng.uniform(0.35, 0.7),
        win_h=rng.uniform(0.35, 0.6),
        ground=rng.choice(3, p=[0.35, 0.4, 0.25]),
        accent=ACCENT_COLOURS[rng.integers(len(ACCENT_COLOURS))],
    )
    roof = record(ROOF, ROOF_COLOURS[rng.integers(len(ROOF_COLOURS))], key)
    b.box(lo, np.array([hi[0], hi[1], top]), side, roof)
    size = hi[:2] - lo[:2]
    if floors >= 4 and rng.random() < 0.3 and size.min() > 8:
        # A set-back upper volume: the silhouette differs from its neighbours'.
        inset = np.minimum(2.0, size / 4)
        upper = side.copy()
        upper["ground"] = 0
        b.box(
            np.array([lo[0] + inset[0], lo[1] + inset[1], top]),
            np.array([hi[0] - inset[0], hi[1] - inset[1], top + rng.integers(1, 4) * floor_h]),
            upper,
            roof,
        )


def _frontage(
    b: MeshBuilder,
    start: np.ndarray,
    along: np.ndarray,
    inward: np.ndarray,
    length: float,
    max_depth: float,
    rng: np.random.Generator,
    key: int,
    tower: bool,
) -> int:
    """Lots of buildings (and gaps with walls, fences or trees) along one side of a block's inner edge."""
    z0 = KERB_M
    t = 0.0
    tower_at = rng.uniform(0, max(length - 12, 0)) if tower else -1.0
    while length - t > 3.0:
        w = min(rng.uniform(8.0, 22.0), length - t)
        if length - t - w < 5.0:
            w = length - t
        key += 1

        def corners(a0: float, a1: float, b0: float, b1: float) -> tuple[np.ndarray, np.ndarray]:
            p = np.array([start + along * a + inward * c for a in (a0, a1) for c in (b0, b1)])
            return np.array([*p.min(0), z0]), np.array([*p.max(0), z0])

        if tower and t <= tower_at < t + w:
            lo, hi = corners(t, t + w, 1.0, 1.0 + min(max_depth, w))
            _building(b, lo, hi, rng, key, floors=int(rng.integers(12, 19)))
        elif rng.random() < 0.8:
            setback = rng.uniform(0.0, 3.0)
            depth = rng.uniform(8.0, max(8.5, max_depth - setback))
            lo, hi = corners(t, t + w, setback, setback + depth)
            _building(b, lo, hi, rng, key, floors=int(rng.choice([1, 2, 2, 3, 3, 4, 4, 5, 6, 7])))
        else:
            kind = rng.integers(3)
            if kind == 0:
                lo, hi = corners(t, t + w, 0.0, 0.3)
                b.box(
                    lo,
                    hi + np.array([0, 0, rng.uniform(1.0, 2.0)]),
                    record(WALL, [[0.55, 0.3, 0.22], [0.6, 0.58, 0.55]][rng.integers(2)], key),
                )
            elif kind == 1:
                lo, hi = corners(t, t + w, 0.0, 0.06)
                b.box(
                    lo,
                    hi + np.array([0, 0, 1.5]),
                    record(FENCE, [[0.2, 0.35, 0.2], [0.6, 0.6, 0.6], [0.45, 0.3, 0.2]][rng.integers(3)], key),
                )
            for _ in range(int(rng.integers(1, 3))):
                p = (
                    start
                    + along * rng.uniform(t + 2, t + max(w - 2, 2.5))
                    + inward * rng.uniform(3.0, max(3.5, max_depth - 3))
                )
                add_tree(b, p[0], p[1], z0, rng, key)
        t += w
    return key


def _block(
    b: MeshBuilder, rect: tuple[float, float, float, float], rng: np.random.Generator, key: int, park: bool, tower: bool
) -> int:
    x0, y0, x1, y1 = rect
    b.box(
        np.array([x0, y0, 0.0]),
        np.array([x1, y1, KERB_M]),
        record(PLAIN, [0.5, 0.5, 0.48], key),
        record(PAVEMENT, [0.4, 0.4, 0.4], key, rect=rect, lot=1 if park else int(rng.random() < 0.3)),
    )
    ix0, iy0, ix1, iy1 = x0 + PAVEMENT_M, y0 + PAVEMENT_M, x1 - PAVEMENT_M, y1 - PAVEMENT_M
    lx, ly = ix1 - ix0, iy1 - iy0
    if park:
        trees: list[np.ndarray] = []
        for _ in range(int(lx * ly / 60)):
            p = rng.uniform([ix0 + 2, iy0 + 2], [ix1 - 2, iy1 - 2])
            if all(np.linalg.norm(p - q) > 5.0 for q in trees):
                trees.append(p)
                add_tree(b, p[0], p[1], KERB_M, rng, key)
        return key + 1
    ns_depth = min(18.0, ly / 2 - 1.0)
    ew_depth = min(18.0, lx / 2 - 1.0)
    sides = (
        (np.array([ix0, iy0]), np.array([1.0, 0]), np.array([0, 1.0]), lx, ns_depth),
        (np.array([ix1, iy1]), np.array([-1.0, 0]), np.array([0, -1.0]), lx, ns_depth),
        (np.array([ix0, iy1 - ns_depth]), np.array([0, -1.0]), np.array([1.0, 0]), ly - 2 * ns_depth, ew_depth),
        (np.array([ix1, iy0 + ns_depth]), np.array([0, 1.0]), np.array([-1.0, 0]), ly - 2 * ns_depth, ew_depth),
    )
    tower_side = int(rng.integers(4)) if tower else -1
    for i, (start, along, inward, length, depth) in enumerate(sides):
        if length > 6.0 and depth > 6.0:
            key = _frontage(b, start, along, inward, length, depth, rng, key, tower=i == tower_side)
    return key + 1


def _kerbside(
    b: MeshBuilder,
    rect: tuple[float, float, float, float],
    layout: StreetLayout,
    rng: np.random.Generator,
    key: int,
    lamps: list[np.ndarray],
) -> None:
    """Trees, lamps and signs on the pavement of every block side that faces a street."""
    x0, y0, x1, y1 = rect
    hw = layout.road_half_width
    # (kerb start, along, towards the road, length, kerb coordinate, street centres it must face)
    sides = (
        (np.array([x0, y0]), np.array([1.0, 0]), np.array([0, -1.0]), x1 - x0, y0, layout.street_y),
        (np.array([x1, y1]), np.array([-1.0, 0]), np.array([0, 1.0]), x1 - x0, y1, layout.street_y),
        (np.array([x0, y1]), np.array([0, -1.0]), np.array([-1.0, 0]), y1 - y0, x0, layout.street_x),
        (np.array([x1, y0]), np.array([0, 1.0]), np.array([1.0, 0]), y1 - y0, x1, layout.street_x),
    )
    for start, along, road, length, kerb, streets in sides:
        if np.abs(np.abs(streets - kerb) - hw).min() > 0.5:
            continue
        inward = -road
        if rng.random() < 0.55:
            spacing = rng.uniform(9.0, 14.0)
            for t in np.arange(rng.uniform(3, spacing), length - 3, spacing):
                p = start + along * t + inward * 1.4
                add_tree(b, p[0], p[1], KERB_M, rng, key)
        phase = rng.uniform(4, 14)
        for t in np.arange(phase, length - 3, 26.0):
            base = np.array([*(start + along * t + inward * 0.4), KERB_M])
            lamps.append(add_lamp(b, base, road, key))
        if rng.random() < 0.6:
            t = rng.choice([2.5, length - 2.5])
            base = np.array([*(start + along * t + inward * 0.6), KERB_M])
            add_sign(b, base, int(abs(along[1]) > 0.5), rng, key)
        for t in np.arange(rng.uniform(5, 40), length - 5, rng.uniform(30, 60)):
            base = np.array([*(start + along * t + inward * 0.5), KERB_M])
            b.box(  # utility pole
                base + np.array([-0.1, -0.1, 0]),
                base + np.array([0.1, 0.1, 8.5]),
                record(METAL, [0.35, 0.28, 0.2], key),
            )


def parking_slots(layout: StreetLayout) -> np.ndarray:
    """Kerbside parking places on both sides of every street segment between junctions."""
    hw = layout.road_half_width
    offset = hw - 1.1
    slots = []
    for axis, streets, cross in ((1, layout.street_x, layout.street_y), (0, layout.street_y, layout.street_x)):
        for c in streets:
            for a0, a1 in pairwise(cross):
                for t in np.arange(a0 + hw + 7.0, a1 - hw - 6.0, 6.5):
                    for side in (-offset, offset):
                        slots.append((c + side, t, axis) if axis == 1 else (t, c + side, axis))
    return np.array(slots, dtype=np.float64).reshape(-1, 3)


def build_world(spec: TownSpec, rng: np.random.Generator) -> World:
    street_x, blocks_x = _intervals(rng, spec.n_streets_x, spec)
    street_y, blocks_y = _intervals(rng, spec.n_streets_y, spec)
    built = (blocks_x[0][0], blocks_y[0][0], blocks_x[-1][1], blocks_y[-1][1])
    layout = StreetLayout(
        street_x, street_y, spec.road_half_width_m, spec.road_half_width_m - 2.2, built, int(rng.integers(1 << 30))
    )
    b = MeshBuilder()
    margin = 400.0
    b.quad(
        np.array(
            [
                [built[0] - margin, built[1] - margin, 0],
                [built[2] + margin, built[1] - margin, 0],
                [built[2] + margin, built[3] + margin, 0],
                [built[0] - margin, built[3] + margin, 0],
            ]
        ),
        np.array([0, 0, 1.0]),
        record(ROAD, [0.1, 0.1, 0.1]),
    )
    rects = [(bx[0], by[0], bx[1], by[1]) for by in blocks_y for bx in blocks_x]
    n = len(rects)
    seeds = rng.integers(1 << 31, size=n)
    templates = rng.choice(n, size=max(1, n // 6), replace=False)
    copies = rng.random(n) < spec.lookalike_share
    seeds[copies] = seeds[rng.choice(templates, size=int(copies.sum()))]  # look-alike blocks
    parks = rng.random(n) < spec.park_share
    towers = set(rng.choice(n, size=min(spec.towers, n), replace=False).tolist())
    lamps: list[np.ndarray] = []
    key = 1
    for i, rect in enumerate(rects):
        key = _block(b, rect, np.random.default_rng(seeds[i]), key, bool(parks[i]), i in towers)
        _kerbside(b, rect, layout, rng, key, lamps)
        key += 1
    vertices, triangles, records = b.build()
    return World(layout, vertices, triangles, records, np.array(lamps).reshape(-1, 3), parking_slots(layout))
