"""Pure computation on mesh arrays: per-face quantities, cleaning, VDF sampling, labels, reconstruction
(numpy/numba/scipy only). Modules: ``mesh`` (areas, normals, corner order, unique edges), ``clean``,
``vdf``, ``labels``, ``reconstruct``, ``faces`` (the face rule), ``arrays``."""

__all__ = ["arrays", "clean", "faces", "labels", "mesh", "reconstruct", "vdf"]
