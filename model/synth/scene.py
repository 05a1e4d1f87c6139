"""One run's ray-casting scene: the static world plus that run's parked cars, in Open3D's RaycastingScene."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from model.synth.materials import take
from model.synth.world import MeshBuilder, World


@dataclass(frozen=True)
class Hits:
    t: np.ndarray  # N ray parameters (inf where nothing was hit); in units of the ray direction's length
    triangle: np.ndarray  # N triangle indices into `TownScene.records` (only valid where hit)
    normal: np.ndarray  # N x 3 unit normals, turned to face the ray
    hit: np.ndarray  # N bool


class TownScene:
    def __init__(self, world: World, extra: MeshBuilder) -> None:
        v2, t2, r2 = extra.build()
        vertices = np.concatenate([world.vertices, v2])
        triangles = np.concatenate([world.triangles, t2 + len(world.vertices)])
        self.records = np.concatenate([world.records, r2])
        self.layout = world.layout
        self.lamps = world.lamps
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(vertices.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(triangles.astype(np.int32))
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(mesh)

    def records_of(self, triangles: np.ndarray) -> np.ndarray:
        """Surface records of the given triangles."""
        return take(self.records, triangles)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        rays = np.concatenate([np.broadcast_to(origins, directions.shape), directions], axis=1).astype(np.float32)
        out = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = out["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t)
        tri = np.where(hit, out["primitive_ids"].numpy().astype(np.int64), 0)
        normal = out["primitive_normals"].numpy().astype(np.float64)
        flip = np.einsum("ij,ij->i", normal, directions) > 0
        normal[flip] *= -1
        return Hits(t, tri, normal, hit)

    def occluded(self, origins: np.ndarray, directions: np.ndarray, t_far: float = np.inf) -> np.ndarray:
        """Whether anything lies between each origin and origin + t_far * direction (shadow rays)."""
        if len(origins) == 0:
            return np.zeros(0, bool)
        rays = np.concatenate([origins, np.broadcast_to(directions, origins.shape)], axis=1).astype(np.float32)
        return self._scene.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=float(t_far)).numpy().astype(bool)
