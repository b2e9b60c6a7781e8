"""The loader's output: a flattened triangle soup as read, before any cleaning."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class RawMesh:
    """A flattened triangle soup as loaded, before any cleaning.

    vertices: (N, 3) float64, world space. faces: (M, 3) int64 (may index out of range or hit
    non-finite vertices; the cleaning stage handles that).
    """

    vertices: np.ndarray
    faces: np.ndarray
    format: str
    n_geometries: int = 0
    n_instances: int = 0
    skipped_primitives: dict = field(default_factory=dict)
