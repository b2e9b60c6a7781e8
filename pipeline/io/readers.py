"""Tolerant readers for the text formats OBJ and OFF.

Broken files are the norm in scraped corpora, so these keep whatever is valid: a bad face index
does not lose the file (the cleaning stage drops that face), a corrupt vertex line becomes a NaN
vertex so later indices keep their meaning. Polygons are fan-triangulated. OBJ material files and
textures are never opened.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import AssetError

_BAD_INDEX = np.iinfo(np.int64).min  # an index that no vertex has


def _fan(poly: list[int], out: list[tuple[int, int, int]]) -> None:
    for i in range(1, len(poly) - 1):
        out.append((poly[0], poly[i], poly[i + 1]))


def _float3(tokens: list[str]) -> tuple[float, float, float]:
    try:
        return float(tokens[0]), float(tokens[1]), float(tokens[2])
    except (ValueError, IndexError):
        return (np.nan, np.nan, np.nan)


def read_obj(data: bytes) -> tuple[np.ndarray, np.ndarray, dict]:
    """vertices (N,3) float64, faces (M,3) int64 (possibly out of range), skipped {kind: count}."""
    verts: list[tuple[float, float, float]] = []
    tris: list[tuple[int, int, int]] = []
    skipped = {"lines": 0, "points": 0, "bad_lines": 0}
    for raw in data.decode("utf-8", errors="replace").splitlines():
        tokens = raw.split()
        if not tokens:
            continue
        key = tokens[0]
        if key == "v":
            verts.append(_float3(tokens[1:4]))
        elif key == "f":
            poly = [_obj_index(t, len(verts)) for t in tokens[1:]]
            if len(poly) < 3:
                skipped["bad_lines"] += 1
            else:
                _fan(poly, tris)
        elif key == "l":
            skipped["lines"] += 1
        elif key == "p":
            skipped["points"] += 1
    v, f = _arrays(verts, tris)
    return v, f, {k: n for k, n in skipped.items() if n}


def _arrays(verts, tris) -> tuple[np.ndarray, np.ndarray]:
    v = np.array(verts, dtype=np.float64).reshape(-1, 3)
    f = np.array(tris, dtype=np.int64).reshape(-1, 3)
    return v, f


def _obj_index(token: str, n_seen: int) -> int:
    try:
        i = int(token.split("/", 1)[0])
    except ValueError:
        return _BAD_INDEX
    if i > 0:
        return i - 1
    if i < 0:
        return n_seen + i  # relative to the vertices read so far
    return _BAD_INDEX  # OBJ indices start at 1


def read_off(data: bytes) -> tuple[np.ndarray, np.ndarray, dict]:
    """vertices (N,3) float64, faces (M,3) int64 of an ASCII OFF (also COFF/NOFF/STOFF variants)."""
    lines = [ln.split("#", 1)[0].split() for ln in data.decode("utf-8", errors="replace").splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines or not lines[0][0].endswith("OFF"):
        raise AssetError("OFF file does not start with an OFF header")
    if "BINARY" in lines[0][1:]:
        raise AssetError("binary OFF is not supported; convert to ASCII OFF, PLY or OBJ")
    head = lines[0][1:] or (lines[1] if len(lines) > 1 else [])
    body = lines[1:] if lines[0][1:] else lines[2:]
    try:
        n_v, n_f = int(head[0]), int(head[1])
    except (ValueError, IndexError):
        raise AssetError("OFF header has no vertex and face counts") from None
    if n_v < 0 or n_f < 0 or n_v + n_f > len(body):
        raise AssetError(f"OFF header declares {n_v} vertices and {n_f} faces but the file has only {len(body)} data lines")
    verts = [_float3(ln) for ln in body[:n_v]]
    tris: list[tuple[int, int, int]] = []
    bad = 0
    for ln in body[n_v:n_v + n_f]:
        try:
            k = int(ln[0])
            poly = [int(t) for t in ln[1:1 + k]]
        except ValueError:
            bad += 1
            continue
        if k < 3 or len(poly) != k:
            bad += 1
            continue
        _fan(poly, tris)
    v, f = _arrays(verts, tris)
    return v, f, ({"bad_lines": bad} if bad else {})
