"""Triangle meshes: the container, gmsh specimen generators, meshio loading, checks.

A `TriMesh` is the input of `ModelBuilder.add_mesh`: conforming (shared-node)
triangles, counter-clockwise, with a material id and a body id per triangle.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import MeshError


@dataclass
class TriMesh:
    """A conforming 2-D triangle mesh.

    points: node coordinates [m], shape (n, 2), float64
    triangles: node indices, shape (m, 3), int64, counter-clockwise
    material: material id per triangle, shape (m,), int64 (default 0)
    body: body id per triangle, shape (m,), int64 (default 0)
    """

    points: np.ndarray
    triangles: np.ndarray
    material: np.ndarray = field(default=None)
    body: np.ndarray = field(default=None)

    def __post_init__(self):
        self.points = np.ascontiguousarray(np.asarray(self.points, dtype=np.float64)[:, :2])
        self.triangles = np.ascontiguousarray(np.asarray(self.triangles, dtype=np.int64))
        m = len(self.triangles)
        if self.material is None:
            self.material = np.zeros(m, dtype=np.int64)
        if self.body is None:
            self.body = np.zeros(m, dtype=np.int64)
        self.material = np.asarray(self.material, dtype=np.int64).reshape(-1)
        self.body = np.asarray(self.body, dtype=np.int64).reshape(-1)
        if self.triangles.ndim != 2 or self.triangles.shape[1] != 3:
            raise MeshError(f"triangles must have shape (m, 3), got {self.triangles.shape}")
        if len(self.material) != m or len(self.body) != m:
            raise MeshError("material and body need one entry per triangle")

    @property
    def signed_areas(self) -> np.ndarray:
        """Signed area of each triangle [m^2] (positive when counter-clockwise)."""
        p = self.points[self.triangles]
        a = p[:, 1] - p[:, 0]
        b = p[:, 2] - p[:, 0]
        return 0.5 * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
