"""Connection-head training pairs, sampled as the paper does (section 3.3): every ground-truth edge
as a positive, and per vertex ``n_knn`` nearby non-edges and ``n_random`` random non-edges."""

from __future__ import annotations

import numba
import numpy as np

from pipeline.geometry.arrays import sorted_unique


def _keys(i: np.ndarray, j: np.ndarray, n: int) -> np.ndarray:
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    return lo.astype(np.int64) * n + hi


def sample_pairs(coords: np.ndarray, edges: np.ndarray, n_knn: int, n_random: int,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Candidate vertex pairs and their labels.

    coords: (n, 3) int vertex voxel coordinates (distinct); edges: (E, 2) int (i < j, unique).
    Per vertex: ``n_knn`` pairs drawn at random from its ``2 * n_knn`` nearest other vertices
    (Euclidean on the voxel grid, among the ``4 * n_knn`` vertices around it in Z-order: an
    approximate kNN, O(n); edges among them skipped), and ``n_random`` vertices drawn
    uniformly (self and edges skipped, so a vertex may get fewer). Returns pairs (P, 2) int64
    with i < j, unique and sorted, and labels (P,) float32, 1 for edges. Every edge is included.
    """
    n = len(coords)
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    ekeys = np.sort(_keys(edges[:, 0], edges[:, 1], max(n, 1)))
    if n < 2:
        return edges.copy(), np.ones(len(edges), np.float32)
    cand = [ekeys]
    if n_knn > 0:
        cand.append(_knn_keys(coords, edges, n_knn, rng))
    if n_random > 0:
        src = np.repeat(np.arange(n, dtype=np.int64), n_random)
        dst = rng.integers(0, n - 1, size=len(src))
        dst += dst >= src  # uniform over the other vertices
        cand.append(_keys(src, dst, n))
    keys = sorted_unique(np.concatenate(cand))
    labels = np.zeros(len(keys), np.float32)
    if len(ekeys):
        pos = np.searchsorted(keys, ekeys)
        labels[pos] = 1.0
    return np.stack([keys // n, keys % n], axis=1), labels


def _knn_keys(coords: np.ndarray, edges: np.ndarray, n_knn: int, rng: np.random.Generator) -> np.ndarray:
    n = len(coords)
    pool = min(2 * n_knn, n - 1)
    q = np.ascontiguousarray(coords, dtype=np.int64)
    order = np.argsort(_morton(q), kind="stable")
    nbr = _window_nearest(q, order, pool, pool)
    return _pick(nbr, rng.random(nbr.shape), edges, n_knn)


@numba.njit(cache=True, nogil=True)
def _spread(x):
    """The low 21 bits of x spread to every third bit."""
    x &= 0x1FFFFF
    x = (x | (x << 32)) & 0x1F00000000FFFF
    x = (x | (x << 16)) & 0x1F0000FF0000FF
    x = (x | (x << 8)) & 0x100F00F00F00F00F
    x = (x | (x << 4)) & 0x10C30C30C30C30C3
    x = (x | (x << 2)) & 0x1249249249249249
    return x


@numba.njit(cache=True, nogil=True)
def _morton(q):
    """(n,) int64 Z-order codes of (n, 3) non-negative int coordinates (< 2^21)."""
    out = np.empty(q.shape[0], np.int64)
    for i in range(q.shape[0]):
        out[i] = (_spread(q[i, 0]) << 2) | (_spread(q[i, 1]) << 1) | _spread(q[i, 2])
    return out


@numba.njit(cache=True, nogil=True)
def _window_nearest(q, order, pool, window):
    """Per vertex, the ``pool`` nearest (squared Euclidean) among the ``window`` vertices before
    and after it in Z-order: an approximate kNN in O(n * window). (n, pool) int64 (vertex ids)."""
    n = q.shape[0]
    out = np.empty((n, pool), np.int64)
    best = np.empty(pool, np.int64)
    dist = np.empty(pool, np.int64)
    for t in range(n):
        i = order[t]
        c = 0
        for u in range(max(0, t - window), min(n, t + window + 1)):
            if u == t:
                continue
            j = order[u]
            dx, dy, dz = q[i, 0] - q[j, 0], q[i, 1] - q[j, 1], q[i, 2] - q[j, 2]
            d = dx * dx + dy * dy + dz * dz
            if c < pool:
                s = c
                c += 1
            elif d < dist[pool - 1]:
                s = pool - 1
            else:
                continue
            while s > 0 and dist[s - 1] > d:
                dist[s] = dist[s - 1]
                best[s] = best[s - 1]
                s -= 1
            dist[s] = d
            best[s] = j
        for s in range(pool):
            out[i, s] = best[s] if s < c else best[0]
    return out


@numba.njit(cache=True, nogil=True)
def _pick(nbr, score, edges, k):
    """Per vertex i, the pair keys of the ``k`` neighbours nbr[i] of lowest score that are not
    edges (all of them when fewer). Edges are looked up in a CSR adjacency: O(E + n * m)."""
    n, m = nbr.shape
    deg = np.zeros(n + 1, np.int64)
    for e in range(edges.shape[0]):
        deg[edges[e, 0] + 1] += 1
        deg[edges[e, 1] + 1] += 1
    for i in range(n):
        deg[i + 1] += deg[i]
    fill = deg[:-1].copy()
    adj = np.empty(deg[n], np.int64)
    for e in range(edges.shape[0]):
        a, b = edges[e, 0], edges[e, 1]
        adj[fill[a]] = b
        fill[a] += 1
        adj[fill[b]] = a
        fill[b] += 1
    stamp = np.full(n, -1, np.int64)
    out = np.empty(n * k, np.int64)
    taken = 0
    sel = np.empty(k, np.int64)
    for i in range(n):
        for t in range(deg[i], deg[i + 1]):
            stamp[adj[t]] = i
        c = 0
        for j in range(m):  # insertion into the k best so far
            if stamp[nbr[i, j]] == i:
                continue
            s = score[i, j]
            if c < k:
                t = c
                c += 1
            elif s < score[i, sel[k - 1]]:
                t = k - 1
            else:
                continue
            while t > 0 and score[i, sel[t - 1]] > s:
                sel[t] = sel[t - 1]
                t -= 1
            sel[t] = j
        for t in range(c):
            a, b = min(i, nbr[i, sel[t]]), max(i, nbr[i, sel[t]])
            out[taken] = a * n + b
            taken += 1
    return out[:taken]

