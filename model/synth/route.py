"""The route through the street grid and how each run drives it.

The route is a closed loop around the grid's perimeter followed by a walk over the junction graph that prefers
the least-driven streets (no U-turns), so it has loops and revisits, some streets in both directions. Every
run drives the same route in the right-hand lane with its own smooth lateral offset (within +-1.5 m), heading
noise and start phase; `Drive.pose(s)` gives the vehicle pose at arc length s.
Yaw convention of the dataset: heading in radians, counter-clockwise from east (x), so yaw 0 drives east.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import numpy as np

from model.synth.materials import StreetLayout

CORNER_RADIUS_M = 6.0
STEP_M = 0.25


def _node_walk(
    nx: int, ny: int, length_m: float, layout: StreetLayout, rng: np.random.Generator
) -> list[tuple[int, int]]:
    perimeter = [(i, 0) for i in range(nx)] + [(nx - 1, j) for j in range(1, ny)]
    perimeter += [(i, ny - 1) for i in range(nx - 2, -1, -1)] + [(0, j) for j in range(ny - 2, -1, -1)]
    nodes = perimeter  # the first loop, counter-clockwise, ends where it started

    def xy(n: tuple[int, int]) -> np.ndarray:
        return np.array([layout.street_x[n[0]], layout.street_y[n[1]]])

    street: dict[frozenset, int] = {}  # how often each street segment was driven, either way
    directed: dict[tuple, int] = {}  # ... and in each direction
    driven = 0.0

    def drive(a: tuple[int, int], b: tuple[int, int]) -> float:
        street[frozenset((a, b))] = street.get(frozenset((a, b)), 0) + 1
        directed[(a, b)] = directed.get((a, b), 0) + 1
        return float(np.linalg.norm(xy(b) - xy(a)))

    for a, b in pairwise(nodes):
        driven += drive(a, b)
    while driven < length_m:
        here, prev = nodes[-1], nodes[-2]
        options = [(here[0] + dx, here[1] + dy) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))]
        options = [o for o in options if 0 <= o[0] < nx and 0 <= o[1] < ny and o != prev]
        # Prefer streets never driven, then streets driven only the other way (revisits in both directions).
        score = {o: (street.get(frozenset((here, o)), 0), directed.get((here, o), 0)) for o in options}
        best = min(score.values())
        choices = [o for o in options if score[o] == best]
        nxt = choices[int(rng.integers(len(choices)))]
        driven += drive(here, nxt)
        nodes.append(nxt)
    return nodes


def _rounded(points: np.ndarray) -> np.ndarray:
    """Polyline through junction centres with each turn replaced by a quadratic Bezier arc, densely sampled."""
    out = [points[0]]
    for prev, corner, nxt in zip(points[:-2], points[1:-1], points[2:]):
        a = (corner - prev) / np.linalg.norm(corner - prev)
        c = (nxt - corner) / np.linalg.norm(nxt - corner)
        if abs(a @ c - 1) < 1e-9:
            out.append(corner)
            continue
        p0, p2 = corner - a * CORNER_RADIUS_M, corner + c * CORNER_RADIUS_M
        t = np.linspace(0, 1, 9)[:, None]
        out.extend((1 - t) ** 2 * p0 + 2 * t * (1 - t) * corner + t**2 * p2)
    out.append(points[-1])
    pts = np.array(out)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    pts = pts[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    dense = np.arange(0.0, s[-1], STEP_M)
    return np.stack([np.interp(dense, s, pts[:, 0]), np.interp(dense, s, pts[:, 1])], axis=1)


@dataclass(frozen=True)
class Route:
    """The centre line of the route, densely sampled every STEP_M metres."""

    xy: np.ndarray  # N x 2
    s: np.ndarray  # N arc lengths

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Centre-line position (N x 2) and unit tangent (N x 2) at arc lengths s."""
        s = np.atleast_1d(np.asarray(s, np.float64))
        xy = np.stack([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])], axis=1)
        ahead = np.stack([np.interp(s + 1.5, self.s, self.xy[:, 0]), np.interp(s + 1.5, self.s, self.xy[:, 1])], axis=1)
        behind = np.stack(
            [np.interp(s - 1.5, self.s, self.xy[:, 0]), np.interp(s - 1.5, self.s, self.xy[:, 1])], axis=1
        )
        tangent = ahead - behind
        return xy, tangent / np.linalg.norm(tangent, axis=1, keepdims=True)


def build_route(layout: StreetLayout, length_m: float, rng: np.random.Generator) -> Route:
    nodes = _node_walk(len(layout.street_x), len(layout.street_y), length_m + 2 * CORNER_RADIUS_M, layout, rng)
    points = np.array([[layout.street_x[i], layout.street_y[j]] for i, j in nodes])
    xy = _rounded(points)
    s = np.arange(len(xy)) * STEP_M
    return Route(xy, s)


@dataclass(frozen=True)
class Drive:
    """One run's way of driving the route: lane position, lateral wander and heading noise, smooth in s."""

    route: Route
    lane_m: float  # lane centre, right of the centre line
    lateral_amp: np.ndarray  # two sine components, |sum| <= max lateral offset
    lateral_wavelength: np.ndarray
    lateral_phase: np.ndarray
    heading_amp_rad: float
    heading_wavelength: float
    heading_phase: float
    start_m: float  # where the first sample is taken

    def lateral(self, s: np.ndarray) -> np.ndarray:
        return self.lane_m + (
            self.lateral_amp * np.sin(2 * np.pi * s[:, None] / self.lateral_wavelength + self.lateral_phase)
        ).sum(1)

    def pose(self, s: np.ndarray | float) -> np.ndarray:
        """Vehicle poses (N x 3: x, y, yaw) at arc lengths s."""
        s = np.atleast_1d(np.asarray(s, np.float64))
        xy, t = self.route.at(s)
        right = np.stack([t[:, 1], -t[:, 0]], axis=1)
        lat = self.lateral(s)
        slope = (self.lateral(s + 0.5) - self.lateral(s - 0.5)) / 1.0
        yaw = np.arctan2(t[:, 1], t[:, 0]) - np.arctan(slope)  # drifting right turns the nose right
        yaw = yaw + self.heading_amp_rad * np.sin(2 * np.pi * s / self.heading_wavelength + self.heading_phase)
        return np.concatenate([xy + right * lat[:, None], yaw[:, None]], axis=1)


def make_drive(
    route: Route, rng: np.random.Generator, max_lateral_m: float = 1.5, heading_noise_rad: float = 0.03
) -> Drive:
    first = rng.uniform(0.2, 0.8) * max_lateral_m
    amp = np.array([first, rng.uniform(0, max_lateral_m - first)]) * rng.choice([-1, 1], 2)
    return Drive(
        route=route,
        lane_m=1.9,
        lateral_amp=amp,
        lateral_wavelength=rng.uniform([80, 25], [200, 60]),
        lateral_phase=rng.uniform(0, 2 * np.pi, 2),
        heading_amp_rad=heading_noise_rad,
        heading_wavelength=rng.uniform(15, 40),
        heading_phase=rng.uniform(0, 2 * np.pi),
        start_m=rng.uniform(0, 5.0),
    )


def vehicle_to_world(pose: np.ndarray) -> np.ndarray:
    """4 x 4 transform of a vehicle frame (x forward, y left, z up, origin on the road) at (x, y, yaw)."""
    x, y, yaw = pose
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1.0]])
