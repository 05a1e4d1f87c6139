"""Per-triangle surface records and the procedural albedo of the synthetic town.

Every triangle of the town carries one record (`SURFACE_DTYPE`): a material, a base colour and, for facades and
fences, a facade frame (origin, horizontal axis, width, base and top height) in which window grids, doors and
shop fronts are drawn from the hit point. The camera (shading) and the LiDAR (intensity) read the same
`surface()` so both sensors see the same world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ROAD, PAVEMENT, FACADE, ROOF, TRUNK, FOLIAGE, METAL, LAMP, SIGN, WALL, FENCE, CAR, GLASS, PLAIN = range(14)

SURFACE_DTYPE = np.dtype(
    [
        ("mat", np.int16),
        ("color", np.float32, 3),
        ("origin", np.float32, 2),  # facade frame: start corner (x, y) of the face ...
        ("axis", np.float32, 2),  # ... unit horizontal direction along the face ...
        ("width", np.float32),  # ... and its length
        ("base_z", np.float32),
        ("top_z", np.float32),
        ("floor_h", np.float32),
        ("win_spacing", np.float32),
        ("win_w", np.float32),  # window width as a fraction of the spacing
        ("win_h", np.float32),  # window height as a fraction of the floor height
        ("ground", np.int16),  # ground floor: 0 windows, 1 shop front, 2 doors
        ("accent", np.float32, 3),  # shop sign / door colour
        ("key", np.int32),  # object id, seeds per-object hashes (lit windows)
        ("rect", np.float32, 4),  # pavement: block x0, y0, x1, y1
        ("lot", np.int16),  # pavement: inner lot 0 paved, 1 grass
    ]
)

GLASS_RGB = np.array([0.06, 0.08, 0.11])
WINDOW_LIGHT_RGB = np.array([1.0, 0.78, 0.45])
MARKING_RGB = np.array([0.85, 0.85, 0.8])


@dataclass(frozen=True)
class StreetLayout:
    """Centre lines of the street grid (x: easting, y: northing) and the extent of the built area."""

    street_x: np.ndarray
    street_y: np.ndarray
    road_half_width: float
    lane_line: float  # distance of the parking-lane line from the centre line
    built: tuple[float, float, float, float]  # x0, y0, x1, y1 of the blocks; grass field beyond
    crosswalk_seed: int


@dataclass(frozen=True)
class Surface:
    albedo: np.ndarray  # N x 3, linear RGB in [0, 1]
    emission: np.ndarray  # N x 3, self-lit radiance (lit windows, lamp heads)
    reflectivity: np.ndarray  # N, LiDAR reflectivity in [0, 1]


def take(records: np.ndarray, index: np.ndarray) -> np.ndarray:
    """records[index] for a SURFACE_DTYPE array, gathered as raw byte rows (numpy's structured gather is slow)."""
    raw = np.ascontiguousarray(records).view(np.uint8).reshape(len(records), SURFACE_DTYPE.itemsize)
    return raw[index].view(SURFACE_DTYPE)[:, 0]


def hash01(*keys: np.ndarray) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per tuple of integer keys (vectorised integer mixing)."""
    h = np.full(np.broadcast(*keys).shape, 0x9E3779B97F4A7C15, dtype=np.uint64)
    for k in keys:
        h ^= (
            np.asarray(k).astype(np.int64).astype(np.uint64)
            + np.uint64(0x9E3779B97F4A7C15)
            + (h << np.uint64(6))
            + (h >> np.uint64(2))
        )
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(31)
    return (h >> np.uint64(40)).astype(np.float64) / float(1 << 24)


def _cells(values: np.ndarray, size: float) -> np.ndarray:
    return np.floor(values / size).astype(np.int64)


def _road(p: np.ndarray, layout: StreetLayout, albedo: np.ndarray, refl: np.ndarray) -> None:
    x, y = p[:, 0], p[:, 1]
    grain = hash01(_cells(x, 0.12), _cells(y, 0.12), 7)
    patch = hash01(_cells(x, 3.0), _cells(y, 3.0), 8)  # repairs and wear
    albedo[:] = (0.085 + 0.025 * grain + 0.03 * patch)[:, None] * np.array([1.0, 1.0, 1.02])
    ix = np.abs(x[:, None] - layout.street_x[None]).argmin(1)
    iy = np.abs(y[:, None] - layout.street_y[None]).argmin(1)
    dx, dy = x - layout.street_x[ix], y - layout.street_y[iy]
    hw = layout.road_half_width
    on_ns, on_ew = np.abs(dx) <= hw, np.abs(dy) <= hw
    crossing = hash01(ix, iy, layout.crosswalk_seed) < 0.6
    marks = np.zeros(len(p), bool)
    # Along-street coordinate a, across-street coordinate c, distance past the junction edge j.
    for street, a, c, j, cross in (
        (on_ns & ~on_ew, y, dx, np.abs(dy) - hw, x),
        (on_ew & ~on_ns, x, dy, np.abs(dx) - hw, y),
    ):
        centre = (np.abs(c) < 0.08) & (np.mod(a, 6.0) < 3.0) & (j > 4.5)
        lane = (np.abs(np.abs(c) - layout.lane_line) < 0.06) & (j > 4.5)
        zebra = crossing & (j > 0.8) & (j < 3.8) & (np.mod(cross, 1.0) < 0.5) & (np.abs(c) < hw - 0.4)
        marks |= street & (centre | lane | zebra)
    albedo[marks] = MARKING_RGB
    refl[:] = 0.08 + 0.05 * grain
    refl[marks] = 0.9  # retro-reflective paint
    x0, y0, x1, y1 = layout.built
    field = (x < x0) | (x > x1) | (y < y0) | (y > y1)
    albedo[field] = np.array([0.16, 0.22, 0.09]) * (0.8 + 0.4 * grain[field, None])


def _pavement(p: np.ndarray, rec: np.ndarray, grass_rgb: np.ndarray, albedo: np.ndarray) -> None:
    x, y = p[:, 0], p[:, 1]
    r = rec["rect"]
    edge = np.minimum.reduce([x - r[:, 0], r[:, 2] - x, y - r[:, 1], r[:, 3] - y])
    tile = hash01(_cells(x, 0.6), _cells(y, 0.6), 11)
    joint = (np.mod(x, 0.6) < 0.03) | (np.mod(y, 0.6) < 0.03)
    albedo[:] = (0.36 + 0.08 * tile - 0.1 * joint)[:, None]
    lot = edge > 3.0
    grass = lot & (rec["lot"] == 1)
    albedo[lot & ~grass] = 0.22 + 0.05 * tile[lot & ~grass, None]
    fine = hash01(_cells(x, 0.2), _cells(y, 0.2), 13)
    albedo[grass] = grass_rgb * (0.75 + 0.5 * fine[grass, None])


def _facade(p: np.ndarray, rec: np.ndarray, lit_fraction: float, albedo: np.ndarray, emission: np.ndarray) -> None:
    s = np.einsum("ij,ij->i", p[:, :2] - rec["origin"], rec["axis"])
    h = p[:, 2] - rec["base_z"]
    fh, sp = rec["floor_h"], rec["win_spacing"]
    floor = np.floor(h / fh)
    fz = h - floor * fh
    ncol = np.maximum(1, np.floor((rec["width"] - 1.0) / sp))
    margin = (rec["width"] - ncol * sp) / 2
    col = np.floor((s - margin) / sp)
    cs = s - margin - col * sp
    in_col = (col >= 0) & (col < ncol) & (np.abs(cs - sp / 2) < rec["win_w"] * sp / 2)
    in_row = np.abs(fz - 0.55 * fh) < rec["win_h"] * fh / 2
    below_roof = p[:, 2] < rec["top_z"] - 0.7
    ground = floor < 1
    window = in_col & in_row & below_roof & (~ground | (rec["ground"] == 0))
    grain = hash01(_cells(s, 0.3), _cells(h, 0.1), rec["key"])
    albedo[:] = rec["color"] * (0.92 + 0.16 * grain[:, None])
    albedo[np.abs(fz) < 0.12] *= 0.8  # floor band
    albedo[window] = GLASS_RGB
    lit = window & (hash01(rec["key"], col, floor) < lit_fraction)
    emission[lit] = WINDOW_LIGHT_RGB * 0.5

    shop = ground & (rec["ground"] == 1)
    glass = shop & (h > 0.4) & (h < fh - 0.7) & (np.mod(s, 3.0) > 0.12)
    sign = shop & (h > fh - 0.6) & (h < fh - 0.1)
    albedo[shop] = rec["color"][shop] * 0.6
    albedo[sign] = rec["accent"][sign]
    albedo[glass] = GLASS_RGB * 1.4
    emission[glass] = WINDOW_LIGHT_RGB * 0.8 * (lit_fraction > 0)

    doors = ground & (rec["ground"] == 2)
    ds = 3 * sp
    door = doors & (np.abs(np.mod(s, ds) - ds / 2) < 0.6) & (h < 2.2)
    albedo[door] = rec["accent"][door] * 0.5


def _fence(p: np.ndarray, rec: np.ndarray, albedo: np.ndarray) -> None:
    s = np.einsum("ij,ij->i", p[:, :2] - rec["origin"], rec["axis"])
    h = p[:, 2] - rec["base_z"]
    slat = (np.mod(s, 0.15) < 0.1) | (np.abs(h - 0.3) < 0.05) | (np.abs(h - 1.2) < 0.05)
    albedo[:] = rec["color"] * np.where(slat, 1.0, 0.3)[:, None]


def surface(
    rec: np.ndarray,
    p: np.ndarray,
    layout: StreetLayout,
    foliage_rgb: np.ndarray,
    grass_rgb: np.ndarray,
    night: bool,
    lit_fraction: float,
) -> Surface:
    """Albedo, emission and LiDAR reflectivity at hit points `p` (N x 3) of triangles with records `rec`."""
    n = len(p)
    albedo = rec["color"].astype(np.float64)
    emission = np.zeros((n, 3))
    refl = np.zeros(n)
    mat = rec["mat"]

    sel = mat == ROAD
    if sel.any():
        a, r = albedo[sel], refl[sel]
        _road(p[sel], layout, a, r)
        albedo[sel], refl[sel] = a, r
    for m, fill in (
        (PAVEMENT, lambda q, rc, a, e: _pavement(q, rc, grass_rgb, a)),
        (FACADE, lambda q, rc, a, e: _facade(q, rc, lit_fraction, a, e)),
        (FENCE, lambda q, rc, a, e: _fence(q, rc, a)),
    ):
        sel = mat == m
        if sel.any():
            a, e = albedo[sel], emission[sel]
            fill(p[sel], take(rec, sel), a, e)
            albedo[sel], emission[sel] = a, e

    # Per-material texture strength: a random grain over 25 cm cells (leaves, roof tiles, concrete).
    amount = np.zeros(n)
    for m, a in ((FOLIAGE, 0.8), (ROOF, 0.2), (TRUNK, 0.3), (WALL, 0.25), (PLAIN, 0.15), (CAR, 0.05), (METAL, 0.1)):
        amount[mat == m] = a
    textured = amount > 0
    q = p[textured]
    grain = hash01(_cells(q[:, 0], 0.25), _cells(q[:, 1], 0.25), _cells(q[:, 2], 0.25), rec["key"][textured])
    sel = mat == FOLIAGE
    albedo[sel] = foliage_rgb * rec["color"][sel]
    albedo[textured] *= (1 - amount[textured] / 2 + amount[textured] * grain)[:, None]
    sel = mat == GLASS
    albedo[sel] = GLASS_RGB
    if night:
        emission[mat == LAMP] = np.array([1.0, 0.85, 0.6]) * 4.0

    lum = np.einsum("ij,j->i", albedo, np.array([0.3, 0.59, 0.11]))
    refl = np.where(mat == ROAD, refl, 0.1 + 0.7 * lum)
    refl[mat == SIGN] = 0.95
    refl[mat == GLASS] = 0.05
    return Surface(np.clip(albedo, 0, 1), emission, np.clip(refl, 0, 1))
