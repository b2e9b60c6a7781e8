"""Near-duplicate meshes: the same shape re-exported (vertices reordered, faces rewound, another file
format, a uniform scale or translation, noise below the finest voxel).

Normalization (bounding-box centre to the origin, largest extent to 1) already removes a uniform
scale and translation, and a re-export keeps the cleaned face count (the vertex count may change:
noise added to the copies of a seam vertex stops them being welded). Hence:

* ``group_key(n_faces)``: the key a run groups on (a Dask ``groupby`` on one column of
  ``assets.parquet``; no all-pairs comparison across the corpus);
* within a group, an asset is compared only with the earlier ones whose ``descriptor`` (the three
  sorted bounding-box extents of the normalized mesh, which the normalize stage records with each
  asset's committed work, so a run loads no mesh to get it) differs by at most ``tolerance``, in input
  order (``NearDuplicateIndex``, incremental, so a run decides an asset once every earlier one is in);
* ``similarity``: the share of points — vertices and face centroids, so connectivity counts — that
  have a point of the other mesh within ``tolerance`` (1.0 for an exact re-export), the smaller of the
  two directions; ``is_near_duplicate`` when at least ``MIN_SIMILARITY``.

Cost: a min / max over the vertices per asset at normalize time; per compared pair one k-d tree per mesh,
O((N + M) log (N + M)). Not caught: a remesh, decimation or retriangulation (the counts change), a
mirror or rotation, noise larger than ``tolerance``, a copy that lost or gained faces.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["DEFAULT_TOLERANCE", "MIN_SIMILARITY", "group_key", "descriptor", "similarity", "NearDuplicateIndex",
           "find_near_duplicates"]

DEFAULT_TOLERANCE = 4.0 / 1024  # 4 finest voxels at the default 1024^3 (normalized units)
MIN_SIMILARITY = 0.99


def group_key(n_faces: int) -> str:
    """The groupable key of a cleaned mesh of ``n_faces`` faces."""
    return f"f{int(n_faces)}"


def descriptor(vertices: np.ndarray) -> np.ndarray:
    """(3,) float64 sorted bounding-box extents of normalized vertices (N, 3) (the largest is 1)."""
    v = np.asarray(vertices, dtype=np.float64)
    if len(v) == 0:
        return np.zeros(3)
    return np.sort(v.max(0) - v.min(0))


def _points(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    return np.concatenate([v, v[f].mean(1)]) if len(f) else v


def similarity(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray],
               tolerance: float = DEFAULT_TOLERANCE) -> float:
    """Share of the points of each mesh (vertices (N, 3) + face centroids of faces (M, 3)) within
    ``tolerance`` of the other mesh's points; the smaller direction. In [0, 1]."""
    pa, pb = _points(*a), _points(*b)
    if len(pa) == 0 or len(pb) == 0:
        return float(len(pa) == len(pb))
    da = cKDTree(pb).query(pa, distance_upper_bound=tolerance)[0]
    db = cKDTree(pa).query(pb, distance_upper_bound=tolerance)[0]
    return float(min(np.isfinite(da).mean(), np.isfinite(db).mean()))


class NearDuplicateIndex:
    """Near-duplicates found incrementally, in input order: :meth:`add` each mesh once, earliest
    first, with its group key; it is compared with the earlier meshes of its group whose descriptors
    are within ``tolerance``, in input order, and is a near-duplicate of the first one at least
    ``min_similarity`` similar (reported as that one's own first when it is a copy itself).

    Whether a mesh is a copy depends only on the meshes before it, so a run can decide it as soon
    as every earlier input is normalized (and sample it then, while later inputs still normalize).
    Meshes are given as loaders and loaded only when their group has a second member; the last
    ``cache`` loaded meshes are kept."""

    def __init__(self, tolerance: float = DEFAULT_TOLERANCE, min_similarity: float = MIN_SIMILARITY,
                 cache: int = 64, similarities: dict | None = None, loader=None):
        """``similarities``: {(key, key): similarity} of pairs compared before (``known``), by the
        items' content keys (``add``'s ``key``, e.g. the cleaned geometry's hash): a pair found there
        is not compared again, so its meshes are not loaded. ``loader(load) -> (vertices, faces)``:
        how ``add``'s ``load`` gives the mesh (without one, ``load`` is called: ``load()``); a
        loader keeps one small value per item (a location) instead of a function."""
        self.tolerance, self.min_similarity, self.cache = tolerance, min_similarity, cache
        self.known: dict = dict(similarities or {})  # (key, key) sorted -> similarity; new pairs added
        self.loader = loader
        self._keys: dict = {}                   # item -> its content key, when given
        self._single: dict = {}                 # group -> its one item (a group of one holds no array)
        self._groups: dict[str, _Group] = {}    # groups of two items or more
        self._loaders: dict = {}
        self._first: dict = {}                  # copy -> its first (not a copy)
        self._added: set = set()
        self._result: dict = {}                 # item -> (first, similarity), for the copies
        self._meshes: dict = {}                 # loaded meshes, insertion-ordered (LRU)
        self._desc: dict = {}                   # descriptors given with ``add`` (24 bytes), until used

    def add(self, item, group: str, load, desc=None, key=None) -> tuple | None:
        """(first, similarity) when ``item`` (``load``: see ``loader``) is a near-duplicate of an
        earlier item, else None. ``desc``: the item's ``descriptor`` when known (its mesh is then
        loaded only to compare it with an earlier one whose descriptor is close); ``key``: a key of
        its content (two items of one key have the same mesh), for ``known``. Adding an item again
        returns its first answer."""
        if item in self._added:
            return self._result.get(item)
        self._added.add(item)
        self._loaders[item] = load
        if desc is not None:
            self._desc[item] = np.asarray(desc, np.float64).tobytes()
        if key is not None:
            self._keys[item] = key
        g = self._groups.get(group)
        if g is None:
            if group not in self._single:
                self._single[group] = item  # the group's first member waits for a second one to be looked at
                return None
            g = self._groups[group] = _Group(self._single.pop(group))
            g.desc[0] = self._descriptor(g.ids[0])
        result = None
        d = self._descriptor(item)
        close = np.flatnonzero(np.abs(g.desc[:len(g.ids)] - d).max(1) <= self.tolerance)
        for pos in close:  # input order
            other = g.ids[pos]
            s = self._similarity(item, other)
            if s >= self.min_similarity:
                result = (self._first.get(other, other), s)
                self._first[item] = result[0]
                self._result[item] = result
                break
        g.append(item, d)
        return result

    def _similarity(self, item, other) -> float:
        a, b = self._keys.get(item), self._keys.get(other)
        pair = (min(a, b), max(a, b)) if a is not None and b is not None else None
        if pair is not None and pair in self.known:
            return self.known[pair]
        s = similarity(self._mesh(item), self._mesh(other), self.tolerance)
        if pair is not None:
            self.known[pair] = s
        return s

    def _descriptor(self, item) -> np.ndarray:
        d = self._desc.pop(item, None)
        return descriptor(self._mesh(item)[0]) if d is None else np.frombuffer(d, np.float64)

    def _mesh(self, item):
        mesh = self._meshes.pop(item, None)
        if mesh is None:
            load = self._loaders[item]
            mesh = self.loader(load) if self.loader is not None else load()
        self._meshes[item] = mesh
        while len(self._meshes) > self.cache:
            self._meshes.pop(next(iter(self._meshes)))
        return mesh


class _Group:
    """One group's items in input order and their descriptors (a growing (capacity, 3) array)."""

    __slots__ = ("ids", "desc")

    def __init__(self, first):
        self.ids: list = [first]
        self.desc = np.zeros((4, 3))

    def append(self, item, d) -> None:
        if len(self.ids) == len(self.desc):
            self.desc = np.concatenate([self.desc, np.zeros_like(self.desc)])
        self.desc[len(self.ids)] = d
        self.ids.append(item)


def find_near_duplicates(meshes: list[tuple[np.ndarray, np.ndarray]], tolerance: float = DEFAULT_TOLERANCE,
                         min_similarity: float = MIN_SIMILARITY) -> list[tuple[int, int, float]]:
    """Within one group (meshes of equal counts, in input order): (later, first, similarity) for
    every mesh that is a near-duplicate of an earlier one (``first``: the earliest that is not a copy
    itself; ``similarity``: to the earliest similar one)."""
    index = NearDuplicateIndex(tolerance, min_similarity, cache=len(meshes))
    out = []
    for i, mesh in enumerate(meshes):
        found = index.add(i, "", lambda mesh=mesh: mesh)
        if found is not None:
            out.append((i, found[0], found[1]))
    return out
