"""Per-asset compute against face count on the shared corpus, a fit, and a projection to Objaverse.

    .venv/bin/python bench/bench_projection.py [--corpus DIR] [--limit N] [--max-faces F] [--repeat 3]
        [--mean-faces 10000,30000,...] [--faces-file CSV [--faces-column faceCount]] [--synthetic-faces N]

Each asset of the corpus (``LATO_SHARED_CORPUS``, else ../shared/corpus; expanded as ``lato shards``
expands a folder) goes through the per-asset work of a ``lato shards`` run at the default settings,
as a Dask worker does it, single thread, kernels warmed first:

* the normalize stage, ``normalize_asset`` (load, clean, normalize, topology and hashes, in a forked
  guarded child) and the mesh row (``schema.mesh_row``);
* the sample stage, ``sample_row_and_figures`` under the same guard (K = 819,200 VDF samples, the
  labels at R = 128, L = 3, the row's encoding, the fidelity figures) and ``row_stats``.

Left out: the Parquet writes of pieces and packed files and the piece reads (orchestration, 0.063 s
per asset in ``bench_shards.py --breakdown``, added to the projection), and the driver's work
(duplicates, near-duplicates, ``assets.parquet``, the manifest).

Time is taken as CPU seconds: this process's ``time.process_time`` plus what the guard's children
spent on the assets (``guard.children_cpu_seconds``), so other jobs on a shared machine
do not inflate it; the wall seconds and the load average are printed beside it. Per asset the median
of ``--repeat`` runs. Assets that fail or are filtered are listed, not fitted. ``--max-faces`` skips
the sample stage (and the repeats) of an asset whose raw face count is above it.

The fit: cost = a + b * faces (least squares on relative error) and cost = c * faces^p (least squares
on log-log); the one with the smaller RMS log residual is used, and its residuals are printed. An
icosphere of ``--synthetic-faces`` (1.3 M) checks the fit beyond the corpus (printed, not fitted).

The projection: CPU per asset = fit(faces) + the orchestration measured by ``bench_shards.py
--breakdown``; core-hours for Objaverse 1.0 (798,759 assets) and Objaverse-XL (10 M, assumed to have
the same face counts) and wall hours on 64 and 512 cores at the parallel efficiency of
``bench_shards.py`` (docs/results.md, Throughput). No published source found tabulates Objaverse's
face counts beyond the low end (``PUBLISHED_LOW_END``, sources in docs/projection.md), and a linear
cost needs only the mean, so the projection is printed at ``--mean-faces`` and between its floor and
its ceiling (every asset at 1 face; at 2,000,000, the default ``lato shards --max-faces``, above which
an asset is filtered after the normalize stage); ``--faces-file`` (e.g.
the ``faceCount`` column of the Objaverse 1.0 annotations as CSV) gives the figure of a real list.
"""

from __future__ import annotations

import os

for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # a shards worker runs one thread (LocalCluster threads_per_worker=1)

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from pipeline.errors import AssetError, AssetStatus  # noqa: E402
from pipeline.format import schema as fmt  # noqa: E402
from pipeline.io.inputs import expand_inputs  # noqa: E402
from pipeline.run.guard import children_cpu_seconds, run_guarded  # noqa: E402
from pipeline.run.normalize import NormalizeConfig, normalize_asset, preload  # noqa: E402
from pipeline.run.sample import SampleConfig, row_stats, sample_row_and_figures, warm_up  # noqa: E402

SHARED = Path(os.environ.get("LATO_SHARED_CORPUS", ROOT.parent / "shared" / "corpus"))


def cpu_seconds() -> float:
    """CPU seconds of this process and of the guard's children on its assets so far."""
    return time.process_time() + children_cpu_seconds()


def one_pass(ref, ncfg: NormalizeConfig, scfg: SampleConfig, max_faces: int | None) -> dict:
    """The asset once through both stages: status, face counts and CPU / wall seconds per stage."""
    c0, w0 = cpu_seconds(), time.perf_counter()
    record, mesh = normalize_asset(ref, ncfg)
    if mesh is not None:
        fmt.mesh_row(record["asset_id"], mesh.vertices, mesh.faces, mesh.center, mesh.scale)
    c1, w1 = cpu_seconds(), time.perf_counter()
    out = {"status": record["status"], "reason": record.get("reason", ""), "raw_faces": record.get("raw_faces"),
           "faces": record.get("n_faces"), "norm_cpu": c1 - c0, "norm_wall": w1 - w0,
           "sample_cpu": 0.0, "sample_wall": 0.0}
    if mesh is None:
        return out
    if max_faces is not None and (out["raw_faces"] or 0) > max_faces:
        out["status"], out["reason"] = "skipped", f"{out['raw_faces']} raw faces > --max-faces {max_faces}"
        return out
    try:
        row, _ = run_guarded(sample_row_and_figures, record["asset_id"], mesh.vertices, mesh.faces, mesh.center,
                             mesh.scale, scfg, limits=ncfg.limits())
        row_stats(row)
    except AssetError as err:
        out["status"], out["reason"] = AssetStatus.FAILED, f"sample stage: {err}"
    out["sample_cpu"], out["sample_wall"] = cpu_seconds() - c1, time.perf_counter() - w1
    return out


def measure(ref, ncfg, scfg, repeat: int, max_faces: int | None) -> dict:
    """Median CPU and wall seconds of ``repeat`` passes (one pass when the asset does not end ok)."""
    passes = [one_pass(ref, ncfg, scfg, max_faces)]
    while passes[0]["status"] == AssetStatus.OK and len(passes) < repeat:
        passes.append(one_pass(ref, ncfg, scfg, max_faces))
    out = dict(passes[0])
    for key in ("norm_cpu", "norm_wall", "sample_cpu", "sample_wall"):
        out[key] = statistics.median(p[key] for p in passes)
    out["cpu"] = statistics.median(p["norm_cpu"] + p["sample_cpu"] for p in passes)
    out["wall"] = statistics.median(p["norm_wall"] + p["sample_wall"] for p in passes)
    out["passes"] = len(passes)
    return out


# ----------------------------------------------------------------------------- the fit


def fit_linear(faces: np.ndarray, cost: np.ndarray) -> tuple[float, float]:
    """(a, b) of cost = a + b * faces, least squares on the relative error (weights 1 / cost)."""
    w = 1.0 / cost
    design = np.stack([np.ones_like(faces), faces], 1) * w[:, None]
    a, b = np.linalg.lstsq(design, cost * w, rcond=None)[0]
    return float(a), float(b)


def fit_power(faces: np.ndarray, cost: np.ndarray) -> tuple[float, float]:
    """(c, p) of cost = c * faces^p, least squares on log cost against log faces."""
    p, log_c = np.polyfit(np.log(faces), np.log(cost), 1)
    return float(np.exp(log_c)), float(p)


class Fit:
    """A cost model of one kind ('linear': a + b F, 'power': c F^p) with its log residuals."""

    def __init__(self, kind: str, params: tuple[float, float], faces: np.ndarray, cost: np.ndarray):
        self.kind, self.params = kind, params
        self.log_residuals = np.log(cost / self(faces))

    def __call__(self, faces):
        x, y = self.params
        f = np.asarray(faces, dtype=np.float64)
        return x + y * f if self.kind == "linear" else x * f ** y

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.log_residuals ** 2)))

    def text(self) -> str:
        x, y = self.params
        form = (f"cost = {x:.4f} s + {y * 1e6:.3f} us x faces" if self.kind == "linear"
                else f"cost = {x:.4f} s x faces^{y:.3f}")
        return (f"{form}   (RMS log residual {self.rms:.3f}, largest |log residual| "
                f"{np.abs(self.log_residuals).max():.3f})")


def best_fit(faces: np.ndarray, cost: np.ndarray) -> tuple[Fit, Fit]:
    """(chosen, other): the linear and the power-law fit, the one with the smaller RMS log residual first."""
    fits = sorted((Fit("linear", fit_linear(faces, cost), faces, cost),
                   Fit("power", fit_power(faces, cost), faces, cost)), key=lambda f: f.rms)
    return fits[0], fits[1]


# ----------------------------------------------------------------------------- the projection

# Objaverse 1.0: 798,759 objects (the uids of ``objaverse.load_uids()``); Objaverse-XL: about 10 M.
OBJAVERSE_1 = 798_759
OBJAVERSE_XL = 10_000_000
# What published figures say of Objaverse 1.0's face counts (docs/projection.md gives the sources):
# only the low end. Each: (lower faces, upper faces, assets, of how many, source).
PUBLISHED_LOW_END = [
    (100, 1_000, 80_000, OBJAVERSE_1,
     "github.com/MrPio/Texture-Anything, 1-annotations_filtering: 100 < faceCount < 1,000 "
     "of the 798,759 annotations leaves ~80,000"),
    (0, 250, 13_500, OBJAVERSE_1,
     "at least: github.com/lucidrains/meshgpt-pytorch/issues/62, 2024-03-12: of the GLBs up to 40 kB, "
     "13.5k have under 250 faces"),
    (0, 400, 37_000, OBJAVERSE_1,
     "about: the same comment, 37k GLBs up to 40 kB ('around 400 faces')"),
]
# per-asset orchestration CPU of a shards run (piece and shard Parquet I/O, forks, hashing):
# `bench_shards.py --breakdown`, docs/results.md "Throughput"
ORCHESTRATION_S = 0.063
# parallel efficiency: 2 workers gave 1.13x of 1 worker (bench_shards.py, docs/results.md "Throughput");
# with the per-asset compute held at its 1-worker time the orchestration allows 1.86x
EFFICIENCIES = {"measured 1.13x on 2 cores": 1.13 / 2, "orchestration ceiling 1.86x on 2 cores": 1.86 / 2}


def expected_cost(fit: Fit, norm_fit: Fit, faces: np.ndarray, max_faces: int) -> float:
    """Mean per-asset CPU seconds over a list of face counts: the whole work up to ``max_faces``
    (``lato shards --max-faces``, default 2,000,000), the normalize stage alone above it (filtered)."""
    f = np.maximum(np.asarray(faces, dtype=np.float64), 1.0)
    return float(np.where(f <= max_faces, fit(f), norm_fit(f)).mean())


def read_faces(path: str, column: str) -> np.ndarray:
    """Face counts from a CSV / TSV with a header (``column``) or a text file of one number a line."""
    import csv

    with open(path, newline="") as fh:
        head = fh.readline()
        fh.seek(0)
        if column not in head:
            return np.array([float(x) for x in fh.read().split()])
        rows = csv.DictReader(fh, delimiter="\t" if "\t" in head else ",")
        return np.array([float(r[column]) for r in rows if r.get(column) not in (None, "")])


def projection(cost_s: float) -> list[tuple[str, int, float, list[float]]]:
    """Per dataset (name, assets, core-hours, wall hours on 64 and 512 cores at each efficiency) at
    ``cost_s`` CPU seconds of compute per asset (the orchestration is added)."""
    out = []
    for name, n in (("Objaverse 1.0", OBJAVERSE_1), ("Objaverse-XL", OBJAVERSE_XL)):
        core_h = n * (cost_s + ORCHESTRATION_S) / 3600
        out.append((name, n, core_h, [core_h / (cores * eff) for eff in EFFICIENCIES.values() for cores in (64, 512)]))
    return out


def print_projection(fit: Fit, norm_fit: Fit, mean_faces: list[int], max_faces: int,
                     faces_file: np.ndarray | None) -> None:
    print()
    print("published face-count figures of Objaverse 1.0 (only the low end):")
    for lo, hi, n, total, source in PUBLISHED_LOW_END:
        print(f"  {lo:>5}-{hi:<6} faces: {n:>7,} of {total:,} ({100 * n / total:.1f}%)  {source}")
    effs = list(EFFICIENCIES.items())
    print(f"CPU per asset = fit(faces) + {ORCHESTRATION_S} s orchestration; core-hours = assets x that / 3600; wall "
          f"hours = core-hours / (cores x efficiency), e1 = {effs[0][1]:.3f} ({effs[0][0]}), "
          f"e2 = {effs[1][1]:.3f} ({effs[1][0]})")
    cases = []
    if faces_file is not None:
        cases.append((f"--faces-file: {len(faces_file):,}, mean {faces_file.mean():,.0f}",
                      expected_cost(fit, norm_fit, faces_file, max_faces)))
    cases.append(("every asset at 1 face (the floor)", float(fit(1))))
    cases += [(f"mean {m:,} faces" + (" (cost at the mean)" if fit.kind != "linear" else ""), float(fit(m)))
              for m in mean_faces]
    cases.append((f"every asset at {max_faces:,} (shards --max-faces)", float(fit(max_faces))))
    print(f"{'case':<50}{'s/asset':>7}  {'dataset':<14}{'core-h':>9}"
          + "".join(f"{f'{c}c e{i + 1}':>9}" for i in range(len(effs)) for c in (64, 512)))
    for label, cost in cases:
        for i, (name, _, core_h, walls) in enumerate(projection(cost)):
            lead = f"{label[:49]:<50}{cost:>7.3f}" if i == 0 else " " * 57
            print(f"{lead}  {name:<14}{core_h:>9,.0f}" + "".join(f"{w:>9.1f}" for w in walls))


def synthetic_check(n_faces: int, fit: Fit, ncfg, scfg, repeat: int) -> None:
    """One icosphere of about ``n_faces`` faces (written as a binary PLY) through the same stages: the
    fit's extrapolation beyond the corpus, measured (not fitted)."""
    import tempfile

    import trimesh

    from pipeline.io.inputs import AssetRef

    sub = max(0, int(round(np.log(max(n_faces, 20) / 20) / np.log(4))))
    mesh = trimesh.creation.icosphere(subdivisions=sub)
    with tempfile.TemporaryDirectory(prefix="lato-bench-") as tmp:
        path = os.path.join(tmp, "icosphere.ply")
        mesh.export(path)
        m = measure(AssetRef(0, "", path, path, work_key=path), ncfg, scfg, repeat, None)
    if m["status"] != AssetStatus.OK:
        print(f"extrapolation check: icosphere of {len(mesh.faces):,} faces {m['status']}: {m['reason']}")
        return
    pred = float(fit(m["raw_faces"]))
    print(f"extrapolation check (not fitted): icosphere of {m['raw_faces']:,} faces, {m['cpu']:.3f} CPU s "
          f"({m['norm_cpu']:.3f} normalize + {m['sample_cpu']:.3f} sample), {m['wall']:.3f} wall s; "
          f"the fit gives {pred:.3f} s (observed / fit {m['cpu'] / pred:.2f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--corpus", default=str(SHARED), help="folder of meshes (default: the shared corpus)")
    ap.add_argument("--limit", type=int, default=None, help="only the first N assets, in path order")
    ap.add_argument("--max-faces", type=int, default=None,
                    help="skip the sample stage of assets with more raw faces than this (reported)")
    ap.add_argument("--repeat", type=int, default=3, help="passes per asset; the median is kept")
    ap.add_argument("--mean-faces", default="10000,30000,50000,100000,300000",
                    help="mean face counts to project at (comma-separated)")
    ap.add_argument("--faces-file", default=None,
                    help="face counts to project from: CSV / TSV with a header, or one number a line")
    ap.add_argument("--faces-column", default="faceCount", help="the --faces-file column (default faceCount)")
    ap.add_argument("--synthetic-faces", type=int, default=1_310_720,
                    help="also time an icosphere of about this many faces, against the fit (0: skip)")
    a = ap.parse_args()

    refs = expand_inputs([a.corpus])[: a.limit]
    ncfg, scfg = NormalizeConfig(), SampleConfig()
    preload()
    warm_up()
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    print(f"{len(refs)} assets from {a.corpus}; K = {scfg.n_points}, R = {scfg.base_resolution}, "
          f"L = {scfg.levels}; median of {a.repeat}; load average {load0[0]:.2f} / {load0[1]:.2f} / {load0[2]:.2f}")
    print(f"{'asset':<46}{'raw faces':>10}{'norm cpu':>10}{'samp cpu':>10}{'cpu s':>9}{'wall s':>9}")
    rows = []
    for ref in refs:
        m = measure(ref, ncfg, scfg, a.repeat, a.max_faces)
        m["name"] = os.path.relpath(ref.path, a.corpus)
        rows.append(m)
        note = "" if m["status"] == AssetStatus.OK else f"  {m['status']}: {m['reason'][:60]}"
        raw = "" if m["raw_faces"] is None else m["raw_faces"]
        print(f"{m['name'][:45]:<46}{raw:>10}{m['norm_cpu']:>10.3f}{m['sample_cpu']:>10.3f}{m['cpu']:>9.3f}"
              f"{m['wall']:>9.3f}{note}", flush=True)
    load1 = os.getloadavg()
    ok = [m for m in rows if m["status"] == AssetStatus.OK and m["raw_faces"]]
    cpu, wall = sum(m["cpu"] for m in ok), sum(m["wall"] for m in ok)
    print(f"{len(ok)} ok of {len(rows)} ({len(rows) - len(ok)} failed, filtered or skipped: not fitted) in "
          f"{time.perf_counter() - t0:.0f} s; ok assets {cpu:.2f} CPU s / {wall:.2f} wall s; load average at the end "
          f"{load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f}")
    if len(ok) < 3:
        raise SystemExit("fewer than 3 assets ended ok: nothing to fit")

    faces = np.array([m["raw_faces"] for m in ok], dtype=np.float64)
    cost = np.array([m["cpu"] for m in ok])
    fit, other = best_fit(faces, cost)
    norm_fit = Fit(fit.kind, (fit_linear if fit.kind == "linear" else fit_power)(
        faces, np.array([m["norm_cpu"] for m in ok])), faces, np.array([m["norm_cpu"] for m in ok]))
    print()
    print(f"fit over {len(ok)} assets ({faces.min():.0f}-{faces.max():.0f} raw faces), CPU seconds per asset:")
    print(f"  used:   {fit.text()}")
    print(f"  other:  {other.text()}")
    print(f"  normalize stage alone ({fit.kind}): {norm_fit.text()}")
    print("residuals of the fit used (observed / fit), by face count:")
    for m, r in sorted(zip(ok, fit.log_residuals), key=lambda x: x[0]["raw_faces"]):
        print(f"  {m['name'][:45]:<46}{m['raw_faces']:>10}{m['cpu']:>9.3f}{float(fit(m['raw_faces'])):>9.3f}"
              f"{np.exp(r):>8.2f}")

    if a.synthetic_faces:
        synthetic_check(a.synthetic_faces, fit, ncfg, scfg, a.repeat)
    faces_file = read_faces(a.faces_file, a.faces_column) if a.faces_file else None
    print_projection(fit, norm_fit, [int(x) for x in a.mean_faces.split(",") if x], ncfg.max_faces, faces_file)


if __name__ == "__main__":
    main()
