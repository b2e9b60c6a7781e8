"""Does a VAE decode a shape's LOD variants at their own vertex counts? Reads the ``metrics.jsonl``
of ``lato reconstruct`` over a ``lato lod`` set and prints, per shape with two or more levels, the
label vertex counts against the decoded ones, the Spearman rho within the shape, and the totals.

    .venv/bin/python bench/bench_lod_decode.py out/vae-f/recon/metrics.jsonl [--baseline out/recon-base-f/metrics.jsonl]

A variant's id is ``<original id>-lod<percent>`` or ``<original id>-faces<count>``
(``pipeline.run.lod``); its shape is the original id. ``n_label_vertices`` is the count the flows'
condition uses (vertices merged at the finest voxel grid), ``n_vertices`` the decoded mesh's.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from collections import defaultdict

from scipy.stats import spearmanr

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from pipeline.run.lod import variant_source  # noqa: E402


def by_shape(path: str) -> dict[str, list[tuple[int, int]]]:
    """shape -> [(label vertices, decoded vertices)] sorted by the label count."""
    shapes = defaultdict(list)
    with open(path) as fh:
        for line in fh:
            r = json.loads(line)
            shapes[variant_source(r["asset_id"])].append((int(r["n_label_vertices"]), int(r["n_vertices"])))
    return {k: sorted(v) for k, v in shapes.items() if len({t for t, _ in v}) >= 2}


def summary(shapes: dict[str, list[tuple[int, int]]]) -> tuple[float, int, int, float]:
    """(median within-shape rho, shapes whose decoded count rises strictly with the label count,
    shapes, median |decoded / label - 1|)."""
    rhos, rising, errs = [], 0, []
    for pairs in shapes.values():
        truth, got = zip(*pairs)
        rhos.append(spearmanr(truth, got).statistic if len(pairs) > 2 else (1.0 if got[1] > got[0] else -1.0))
        rising += all(b > a for a, b in zip(got, got[1:]))
        errs += [abs(g / t - 1) for t, g in pairs if t]
    return statistics.median(rhos), rising, len(shapes), statistics.median(errs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("metrics", help="metrics.jsonl of `lato reconstruct`")
    ap.add_argument("--baseline", default=None, help="another metrics.jsonl over the same assets, summarised beside it")
    ap.add_argument("--rows", action="store_true", help="also print one row per shape")
    args = ap.parse_args()
    shapes = by_shape(args.metrics)
    if args.rows:
        print("| shape | label vertices → decoded, per level |")
        print("|---|---|")
        for k, pairs in sorted(shapes.items(), key=lambda kv: kv[1][-1][0]):
            print(f"| {k[:8]} | " + ", ".join(f"{t:,} → {g:,}" for t, g in pairs) + " |")
        print()
    print("| run | shapes (≥ 2 levels) | median within-shape Spearman rho | decoded count rising strictly | "
          "median abs(decoded / label − 1) |")
    print("|---|---:|---:|---:|---:|")
    runs = [(args.metrics, shapes)] + ([(args.baseline, by_shape(args.baseline))] if args.baseline else [])
    for path, run_shapes in runs:
        rho, rising, n, err = summary(run_shapes)
        print(f"| {os.path.dirname(path) or path} | {n} | {rho:.3f} | {rising} of {n} | {err:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
