"""Headless pictures of one asset: an orthographic camera, a z-buffered flat-shaded triangle
rasterizer (numba; any face count in well under a second) and voxel cubes. The output is an
image array that ``figures`` places in a matplotlib figure; nothing here needs a display.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

LIGHT = np.array([-0.45, 0.6, 0.66])  # view space: from the upper left, in front
LIGHT = LIGHT / np.linalg.norm(LIGHT)


@dataclass(frozen=True)
class Camera:
    """Orthographic view: rotate about the up axis (y, glTF's convention) by ``azimuth`` degrees,
    then tilt by ``elevation``; view space has x right, y up, z towards the viewer. ``center`` and
    ``half`` are the square window (view-space x, y) that the picture shows."""

    azimuth: float = 35.0
    elevation: float = 25.0
    center: tuple[float, float] = (0.0, 0.0)
    half: float = 0.6

    def rotation(self) -> np.ndarray:
        a, e = math.radians(self.azimuth), math.radians(self.elevation)
        ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        rx = np.array([[1, 0, 0], [0, math.cos(e), -math.sin(e)], [0, math.sin(e), math.cos(e)]])
        return rx @ ry

    def view(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) world points -> (n, 3) view-space points (float64)."""
        return np.asarray(points, np.float64) @ self.rotation().T

    def extent(self) -> tuple[float, float, float, float]:
        (cx, cy), h = self.center, self.half
        return cx - h, cx + h, cy - h, cy + h

    @classmethod
    def fitting(cls, vertices: np.ndarray, margin: float = 1.06, **angles) -> "Camera":
        """The camera whose square window just holds ``vertices`` (n, 3)."""
        cam = cls(**angles)
        v = cam.view(vertices)[:, :2] if len(vertices) else np.zeros((1, 2))
        lo, hi = v.min(0), v.max(0)
        half = max(float((hi - lo).max()) / 2 * margin, 1e-3)
        return cls(azimuth=cam.azimuth, elevation=cam.elevation, center=tuple((lo + hi) / 2), half=half)


def face_shades(view_vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M,) float64 in [0.3, 1]: two-sided Lambert shading of each face (meshes need not be oriented)."""
    tri = view_vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1)
    cos = np.abs(n @ LIGHT) / np.where(length > 0, length, 1.0)
    return 0.3 + 0.7 * cos


def rasterize(vertices: np.ndarray, faces: np.ndarray, camera: Camera, size: int, supersample: int = 2) -> np.ndarray:
    """Flat-shaded picture of a mesh: (size, size) float32 shade in [0.3, 1], NaN where no face is.

    vertices: (N, 3) float, faces: (M, 3) int. Each pixel shows the nearest face covering its
    centre (z-buffer), at ``supersample``² samples per pixel averaged over the covered ones.
    """
    big = size * supersample
    view = camera.view(vertices)
    faces = np.ascontiguousarray(faces, np.int64)
    shade = face_shades(view, faces) if len(faces) else np.zeros(0)
    cx, cy = camera.center
    px = (view[:, 0] - (cx - camera.half)) / (2 * camera.half) * big
    py = ((cy + camera.half) - view[:, 1]) / (2 * camera.half) * big
    image = np.zeros((big, big), np.float64)
    depth = np.full((big, big), -np.inf)
    _raster(px, py, view[:, 2].copy(), faces, shade, image, depth)
    covered = np.isfinite(depth).reshape(size, supersample, size, supersample)
    total = image.reshape(size, supersample, size, supersample).sum(axis=(1, 3))
    count = covered.sum(axis=(1, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(count > 0, total / count, np.nan)
    return out.astype(np.float32)


@numba.njit(cache=True, nogil=True)
def _raster(px, py, pz, faces, shade, image, depth):  # pragma: no cover - compiled
    h, w = image.shape
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        x0, y0, x1, y1, x2, y2 = px[a], py[a], px[b], py[b], px[c], py[c]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if abs(area) < 1e-12:
            continue
        lo_x = max(int(math.floor(min(x0, x1, x2))), 0)
        hi_x = min(int(math.ceil(max(x0, x1, x2))), w - 1)
        lo_y = max(int(math.floor(min(y0, y1, y2))), 0)
        hi_y = min(int(math.ceil(max(y0, y1, y2))), h - 1)
        inv = 1.0 / area
        for j in range(lo_y, hi_y + 1):
            sy = j + 0.5
            for i in range(lo_x, hi_x + 1):
                sx = i + 0.5
                w0 = ((x1 - sx) * (y2 - sy) - (x2 - sx) * (y1 - sy)) * inv
                w1 = ((x2 - sx) * (y0 - sy) - (x0 - sx) * (y2 - sy)) * inv
                w2 = 1.0 - w0 - w1
                if w0 >= 0.0 and w1 >= 0.0 and w2 >= 0.0:
                    z = w0 * pz[a] + w1 * pz[b] + w2 * pz[c]
                    if z > depth[j, i]:
                        depth[j, i] = z
                        image[j, i] = shade[f]


_CUBE_CORNERS = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], np.float64)
_CUBE_FACES = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                        [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int64)


def voxel_cubes(voxels: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """The cubes of voxels (n, 3) int on a ``resolution``³ grid over [-0.5, 0.5]³, as a mesh:
    vertices (8n, 3) float64, faces (12n, 3) int64."""
    n = len(voxels)
    corners = (np.asarray(voxels, np.float64)[:, None, :] + _CUBE_CORNERS[None]) / resolution - 0.5
    faces = _CUBE_FACES[None] + 8 * np.arange(n)[:, None, None]
    return corners.reshape(-1, 3), faces.reshape(-1, 3)


def subsample(n: int, limit: int, seed: int = 0) -> np.ndarray:
    """Sorted indices of at most ``limit`` of ``n`` items (all of them when n <= limit), seeded."""
    if n <= limit:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=limit, replace=False))
