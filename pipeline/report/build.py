"""``lato report``: one self-contained HTML page a curator reads at a glance.

Sections: overview, status and failure reasons, geometry histograms, topology fractions, the
oracle's fidelity (with each filter threshold's effect when the run recorded the curation
columns), slowest and largest assets, a gallery (seeded sample + worst by oracle recall) and the
run's config and versions. Reads the dataset through ``pipeline.format`` only.
"""

from __future__ import annotations

import json
import os
import posixpath
import time
from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import AssetStatus
from pipeline.eval.oracle import oracle_row
from pipeline.format import layout
from pipeline.format import schema as fmt
from pipeline.format.codec import decode_row
from pipeline.format.storage import Store, open_output
from pipeline.report import data, figures, page
from pipeline.report.page import esc, num


@dataclass(frozen=True)
class ReportOptions:
    """How much the report shows: ``sample`` seeded gallery assets (``seed``), ``worst`` more by
    oracle face recall, ``top`` rows in the slowest and largest tables, ``oracle_points`` surface
    points per side for the gallery's Chamfer distances (as ``lato oracle --points``); ``oracle_json``:
    the per-asset lines of ``lato oracle DIR --json PATH``, whose figures then cover every asset."""

    sample: int = 8
    worst: int = 4
    seed: int = 0
    top: int = 10
    oracle_points: int = 100_000
    oracle_json: str | None = None

    def __post_init__(self):
        for name in ("sample", "worst", "top"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.oracle_points <= 0:
            raise ValueError(f"oracle_points must be positive, got {self.oracle_points}")


@dataclass
class GalleryItem:
    pick: data.GalleryPick
    record: dict
    png: bytes | None = None
    shown: dict = field(default_factory=dict)  # counts behind the pictures
    oracle: dict = field(default_factory=dict)
    error: str = ""


def build_report(out_dir: str | Store, html_path: str, options: ReportOptions = ReportOptions()) -> dict:
    """Write the report of the dataset folder ``out_dir`` (a folder, an fsspec URL or a Store) to the
    local file ``html_path`` (atomically).

    Returns {'path', 'bytes', 'seconds', 'images', 'gallery', 'assets'}.
    """
    start = time.perf_counter()
    out_dir = open_output(out_dir)
    assets = data.read_asset_columns(out_dir)
    manifest = data.read_manifest(out_dir)
    oracle = data.read_oracle_results(options.oracle_json, assets) if options.oracle_json else {}
    gallery = _gallery(out_dir, assets, options, oracle)
    sections = [
        _overview(assets, manifest),
        _status(assets),
        _geometry(assets, manifest),
        _topology(assets),
        _fidelity(assets, manifest, gallery, oracle),
        _extremes(assets, options),
        _gallery_section(gallery, options, assets.known("oracle_face_recall")),
        _run(manifest),
    ]
    name = os.path.basename(os.path.abspath(out_dir.root)) if out_dir.local else posixpath.basename(out_dir.url)
    title = f"Curation report · {name}"
    subtitle = (f"{esc(out_dir.url)} · {len(assets):,} assets · built "
                f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} by <code>lato report</code>")
    doc = page.document(title, subtitle, sections)
    _write_atomic(html_path, doc)
    return {"path": html_path, "bytes": os.path.getsize(html_path), "seconds": time.perf_counter() - start,
            "images": doc.count("<img "), "gallery": len(gallery), "assets": len(assets)}


def _write_atomic(path: str, text: str) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    layout.write_file_atomic(path, text)


# ---------------------------------------------------------------------------------------------
# sections


def _counts(assets: data.Assets) -> dict[str, int]:
    values, counts = np.unique(assets.col("status"), return_counts=True)
    return {str(v): int(c) for v, c in zip(values, counts)}


def _overview(assets: data.Assets, manifest: dict) -> str:
    counts = _counts(assets)
    ok = assets.mask(AssetStatus.OK)
    totals = manifest.get("totals", {})
    items = [(f"{len(assets):,}", "assets", "")]
    items += [(f"{counts.get(s, 0):,}", s, s) for s in ("ok", "failed", "filtered", "duplicate")]
    items.append((f"{int(np.nansum(assets.col('n_faces')[ok])):,}", "faces (ok assets)", ""))
    if totals.get("shard_rows"):
        items.append((f"{totals.get('points', 0):,}", "VDF points stored", ""))
        items.append((page.nbytes(totals.get("shard_bytes", 0)), f"in {totals.get('shards', 0)} shard file(s)", ""))
        if totals.get("points"):
            items.append((f"{totals['shard_bytes'] / totals['points']:.2f}", "stored bytes per point", ""))
    if not manifest:
        items.append(("none", "manifest.json (unfinished run?)", "failed"))
    return page.section("Overview", page.cards(items), "overview")


REASON_ROWS = 15


def _status(assets: data.Assets) -> str:
    counts = _counts(assets)
    groups, left = data.reason_groups(assets, limit=REASON_ROWS)
    rows = []
    for g in groups:
        rec = assets.record(g.example_index)
        rows.append([esc(g.status), num(g.count), f"<code>{esc(g.pattern)}</code>",
                     f"{esc(g.example_reason)}<br><code>{esc(rec['asset_id'])}</code> "
                     f"{esc(_short(rec['source'], 70))}"])
    table = (page.table(["status", "assets", "reason (particulars as N, '…')", "example: reason, asset, source"],
                        rows, {1})
             if rows else '<p class="note">No asset failed or was filtered.</p>')
    if left:
        table += f'<p class="note">{left} rarer reason pattern(s) not shown.</p>'
    dup = counts.get("duplicate", 0)
    dup_note = (f'<p class="note">{dup:,} duplicate(s) of an earlier asset: same id or geometry '
                "(<code>duplicate_of</code> names it).</p>") if dup else ""
    body = (f'<div class="split"><div>{page.img(figures.status_bars(counts), "assets by status")}</div>'
            f"<div><h3>Commonest reasons</h3>{table}{dup_note}</div></div>{_formats(assets)}")
    return page.section("Status and failure reasons", body, "status")


def _formats(assets: data.Assets) -> str:
    rows = [[esc(r.format or "unknown content"), num(sum(r.counts.values())),
             *(num(r.counts.get(s, 0)) for s in ("ok", "failed", "filtered", "duplicate")),
             f"<code>{esc(r.top_reason)}</code> ({num(r.top_reason_count)})" if r.top_reason else ""]
            for r in data.format_rows(assets)]
    if not rows:
        return ""
    return ("<h3>By format</h3>" + page.table(["format", "assets", "ok", "failed", "filtered", "duplicate",
                                                "commonest failure"], rows, {1, 2, 3, 4, 5}))


def _geometry(assets: data.Assets, manifest: dict) -> str:
    ok = assets.mask(AssetStatus.OK)
    sampled = ok & ~np.isnan(assets.col("n_active_voxels"))

    def col(name, where):
        return assets.col(name)[where]

    plots = [
        figures.histogram({"ok": col("n_faces", ok)}, "faces", "faces", log=True),
        figures.histogram({"ok": col("n_vertices", ok)}, "vertices", "vertices", log=True),
        figures.histogram({"ok": col("n_components", ok)}, "components", "components", log=True),
        figures.histogram({"sampled": col("n_active_voxels", sampled)}, "active voxels at R", "voxels", log=True),
        figures.histogram({"sampled": col("n_vertex_collisions", sampled)}, "vertex collisions",
                          "vertices sharing a finest voxel", log=True),
        figures.histogram({"sampled": col("row_bytes", sampled)}, "row bytes per asset",
                          "shard row bytes (uncompressed)", log=True),
        figures.histogram({"normalize": assets.col("seconds"), "sample": assets.col("sample_seconds")},
                          "per-asset seconds", "wall seconds per stage", log=True),
    ]
    imgs = "".join(page.img(p, "histogram") for p in plots if p is not None)
    totals = manifest.get("totals", {})
    note = ""
    if totals.get("shard_rows"):
        note = (f'<p class="note">Stored on disk: {page.nbytes(totals["shard_bytes"] / totals["shard_rows"])} '
                "per asset on average (shard files / rows, compressed), against a mean uncompressed row of "
                f"{page.nbytes(float(np.nanmean(col('row_bytes', sampled))) if sampled.any() else 0)}. "
                "Dashed line: median. Log axes; zeros are counted in the legend.</p>")
    return page.section("Geometry and cost", note + f'<div class="grid">{imgs}</div>', "geometry")


def _topology(assets: data.Assets) -> str:
    ok = assets.mask(AssetStatus.OK)
    n_ok = int(ok.sum())
    if not n_ok:
        return page.section("Topology", '<p class="note">No ok assets.</p>', "topology")
    flags = [("watertight", "is_watertight"), ("two-manifold", "is_two_manifold"),
             ("manifold (manifold3d)", "is_manifold")]
    rows = [(label, int(assets.col(c)[ok].sum()), n_ok) for label, c in flags]
    not_wt = n_ok - rows[0][1]
    not_mf = n_ok - rows[2][1]
    text = (f"<p>A watertight-only pipeline (implicit fields, SDF or occupancy) would have thrown away "
            f"<b>{not_wt:,} of {n_ok:,}</b> ok assets ({100 * not_wt / n_ok:.1f}%); one needing a manifold3d-valid "
            f"solid, <b>{not_mf:,}</b> ({100 * not_mf / n_ok:.1f}%). This dataset keeps them all: "
            "cleaning never requires watertightness.</p>")
    b = assets.col("boundary_edges")[ok]
    nm = assets.col("nonmanifold_edges")[ok]
    text += (f'<p class="note">Assets with boundary edges: {int((b > 0).sum()):,}; with non-manifold edges: '
             f"{int((nm > 0).sum()):,}; "
             f"median components {num(float(np.nanmedian(assets.col('n_components')[ok])))}.</p>")
    body = (f'<div class="split"><div>{page.img(figures.fraction_bars(rows), "topology fractions")}</div>'
            f"<div>{text}</div></div>")
    return page.section("Topology", body, "topology")


FIDELITY = "Fidelity: the labels-only oracle"


def _fidelity(assets: data.Assets, manifest: dict, gallery: list[GalleryItem], oracle: dict[str, dict]) -> str:
    """Recall/precision over every asset when the run recorded them; CD over every asset of a
    ``lato oracle --json`` file when given, else over the gallery (measured by this report)."""
    measured = list(oracle.values()) or [g.oracle for g in gallery if g.oracle]
    if oracle:
        where, scope = "lato oracle", f"all {len(measured)} assets of the <code>lato oracle --json</code> file"
    else:
        where, scope = "gallery", f"the {len(measured)} gallery assets"
    recorded = assets.known("oracle_face_recall")
    if not recorded and not measured:
        return page.section(FIDELITY, '<p class="note">No asset has labels to rebuild from (no shard rows: a '
                            "normalize-only run, or no asset ok), so there is nothing for the oracle to measure.</p>",
                            "fidelity")
    if recorded:
        plots = _recorded_plots(assets)
        note = ("Recall, precision and collision rate from the sample stage's labels-only oracle "
                "(<code>oracle_*</code> columns of assets.parquet), every asset that has them. ")
    else:
        plots = [figures.histogram({where: [m["face_recall"] for m in measured]}, f"face recall ({where})", "recall",
                                   unit_range=True),
                 figures.histogram({where: [m["face_precision"] for m in measured]}, f"face precision ({where})",
                                   "precision", unit_range=True)]
        note = ("This run's assets table has no oracle figures (a run from before fidelity-aware curation), so "
                f"recall and precision below cover {scope} only. ")
    plots.append(figures.histogram({where: [m["cd_l1"] for m in measured]}, f"Chamfer L1 ({where})", "CD-L1", log=True))
    note += (f"Chamfer L1 needs dense sampling: it covers {scope} (as <code>lato oracle</code> measures it; about "
             "0.002 is the sampling floor for a unit-size mesh).")
    parts = [f'<p class="note">{note}</p>',
             '<div class="grid">' + "".join(page.img(p, "histogram") for p in plots if p is not None) + "</div>",
             _threshold_tables(data.threshold_effects(assets, manifest.get("config", {})))]
    return page.section(FIDELITY, "".join(parts), "fidelity")


def _recorded_plots(assets: data.Assets) -> list[bytes | None]:
    """Histograms of the curation columns the run wrote."""
    specs = [("oracle_face_recall", "oracle face recall", "recall", {"unit_range": True}),
             ("oracle_face_precision", "oracle face precision", "precision", {"unit_range": True}),
             ("collision_rate", "collision rate", "share of vertices merged", {"log": True}),
             ("max_faces_per_edge", "max faces per edge", "faces on the busiest edge", {"integer": True})]
    return [figures.histogram({"assets": assets.col(column)}, title, xlabel, **kw)
            for column, title, xlabel, kw in specs if assets.known(column)]


def _threshold_tables(effects: list[data.ThresholdEffect]) -> str:
    """One table per filter option: what each threshold removes and what the kept assets' worst decile is."""
    if not effects:
        return ('<p class="note">Filter thresholds (<code>--min-face-recall</code>, <code>--min-face-precision</code>, '
                "<code>--max-collision-rate</code>) need the curation columns; this run has none.</p>")
    tables = []
    for option in dict.fromkeys(e.option for e in effects):
        rows, marked = [], set()
        for e in (e for e in effects if e.option == option):
            if e.configured:
                marked.add(len(rows))
            rows.append([f"<code>{e.threshold:g}</code>" + (" this run" if e.configured else ""),
                         f"{num(e.assets_removed)} of {num(e.assets_with_value)} "
                         f"({_share(e.assets_removed, e.assets_with_value)})",
                         f"{num(e.faces_removed)} ({_share(e.faces_removed, e.faces_with_value)})",
                         num(e.p10_recall_kept), num(e.p10_precision_kept)])
        tables.append(page.table([option, "assets", "faces", "p10 recall", "p10 precision"], rows, {1, 2, 3, 4},
                                 marked))
    return ("<h3>What each filter threshold removes (assets, faces) and keeps (worst decile)</h3>"
            '<div class="cols3">' + "".join(f"<div>{t}</div>" for t in tables) + "</div>"
            '<p class="note">Among the assets that have the figure; p10 recall / precision: the worst decile of the '
            "assets the threshold keeps. A threshold the run used is highlighted.</p>")


def _share(part: int, whole: int) -> str:
    return f"{100 * part / max(whole, 1):.1f}%"


def _extremes(assets: data.Assets, options: ReportOptions) -> str:
    seconds = np.nan_to_num(assets.col("seconds")) + np.nan_to_num(assets.col("sample_seconds"))
    faces = np.nan_to_num(assets.col("n_faces"), nan=-1)
    slow = np.argsort(-seconds, kind="stable")[:options.top]
    large = [i for i in np.argsort(-faces, kind="stable")[:options.top] if faces[i] >= 0]
    headers = ["asset", "source", "status", "faces", "vertices", "normalize s", "sample s", "row bytes"]

    def rows(indices):
        out = []
        for i in indices:
            r = assets.record(i)
            out.append([f"<code>{esc(r['asset_id'])}</code>", esc(_short(r["source"], 60)), esc(r["status"]),
                        num(r["n_faces"]), num(r["n_vertices"]), num(r["seconds"], 3), num(r["sample_seconds"], 3),
                        page.nbytes(r["row_bytes"]) if r["row_bytes"] is not None else "–"])
        return out

    body = (f"<h3>Slowest (normalize + sample seconds)</h3>{page.table(headers, rows(slow), {3, 4, 5, 6, 7})}"
            f"<h3>Largest (faces after cleaning)</h3>{page.table(headers, rows(large), {3, 4, 5, 6, 7})}")
    return page.section("Slowest and largest assets", body, "extremes")


def _gallery(out_dir: Store, assets: data.Assets, options: ReportOptions, oracle: dict[str, dict]) -> list[GalleryItem]:
    """Decode, draw and measure each picked asset (unless ``oracle`` has its figures already); a row
    that cannot be read is reported, not fatal."""
    items = []
    for pick in data.gallery_picks(assets, options.sample, options.worst, options.seed):
        rec = assets.record(pick.index)
        item = GalleryItem(pick, rec)
        try:
            row = layout.read_row(out_dir, rec["shard_file"], rec["asset_id"], fmt.SHARD_SCHEMA)
            arrays = decode_row(row)
            item.png = figures.gallery_figure(arrays, int(row["base_resolution"]))
            item.shown = {"points": len(arrays["points"]), "voxels": len(arrays["vertex_voxels_0"]),
                          "resolution": int(row["base_resolution"]), "finest": int(row["n_vertex_voxels"])}
            item.oracle = oracle.get(rec["asset_id"]) or oracle_row(row, n_points=options.oracle_points)
        except (OSError, KeyError, ValueError) as err:
            item.error = f"{type(err).__name__}: {err}"
        items.append(item)
    return items


def _gallery_section(gallery: list[GalleryItem], options: ReportOptions, recorded: bool) -> str:
    if not gallery:
        return page.section("Gallery", '<p class="note">No asset has a shard row to show.</p>', "gallery")
    figs = []
    for g in gallery:
        r, o = g.record, g.oracle
        tag = ('<span class="tag worst">worst recall</span>' if g.pick.why == "worst recall"
               else '<span class="tag">sample</span>')
        facts = (f"{num(r['n_faces'])} faces · {num(r['n_vertices'])} vertices · {num(r['n_components'])} components · "
                 f"{'watertight' if r['is_watertight'] else 'not watertight'} · "
                 f"{num(r['n_vertex_collisions'])} collisions")
        if g.shown:
            s = g.shown
            points = (f"{num(s['points'])} VDF points (up to {num(figures.POINT_LIMIT)} drawn)" if s["points"]
                      else "no VDF samples stored")
            facts += (f"<br>{points} · {num(s['voxels'])} vertex voxels at {s['resolution']}³, "
                      f"{num(s['finest'])} at the finest level")
        if o:
            facts += (f" · oracle recall {o['face_recall']:.4f}, precision {o['face_precision']:.4f}, "
                      f"CD-L1 {num(o['cd_l1'], 3)}")
        caption = (f"<figcaption>{tag}<code>{esc(r['asset_id'])}</code> {esc(_short(r['source'], 90))}"
                   f"<br>{facts}</figcaption>")
        picture = (page.img(g.png, f"asset {r['asset_id']}") if g.png
                   else f'<p class="error">could not draw: {esc(g.error)}</p>')
        figs.append(f"<figure>{picture}{caption}</figure>")
    n_sample = sum(g.pick.why == "sample" for g in gallery)
    n_worst = len(gallery) - n_sample
    why_none = "the run recorded no oracle recall" if not recorded else "no other asset's oracle recall is below 1"
    worst = (f"then the {n_worst} others with the lowest oracle face recall below 1" if n_worst else
             f"no 'worst recall' picks ({why_none})" if options.worst else "no 'worst recall' picks")
    note = (f'<p class="note">{n_sample} asset(s) drawn with seed {options.seed} from those with a shard row, '
            f"{worst}. Left: the clean mesh, "
            "flat-shaded. Middle: the VDF points (a seeded subsample), coloured by the mean length of their three "
            "displacement vectors. Right: the vertex voxels at the octree's base level R as cubes.</p>")
    return page.section("Gallery", note + '<div class="gallery">' + "".join(figs) + "</div>", "gallery")


def _run(manifest: dict) -> str:
    if not manifest:
        return page.section("Run", f'<p class="error">{esc(layout.MANIFEST_FILE)} is missing: '
                                   "the run did not finish.</p>", "run")
    facts = [["code version", f"<code>{esc(manifest.get('code_version', '?'))}</code>"],
             ["format", f"{esc(manifest.get('format', '?'))}, "
                        f"schema version {esc(manifest.get('schema_version', '?'))}"],
             ["config hash", f"<code>{esc(manifest.get('config_hash', '?'))}</code>"]]
    files = manifest.get("files", {})
    for kind, entries in files.items():
        facts.append([f"{esc(kind)} files", f"{len(entries)} ({page.nbytes(sum(e['bytes'] for e in entries))}, "
                                           f"{sum(e['rows'] for e in entries):,} rows)"])
    libs = [[esc(k), f"<code>{esc(v)}</code>"] for k, v in sorted(manifest.get("libraries", {}).items())]
    config = json.dumps(manifest.get("config", {}), indent=2, sort_keys=True)
    body = (f'<div class="cols2"><div><h3>Run</h3>{page.table(["", ""], facts)}<h3>Libraries</h3>'
            f'{page.table(["library", "version"], libs)}</div>'
            f"<div><h3>Config</h3><pre>{esc(config)}</pre></div></div>")
    return page.section("Run: config, code and library versions", body, "run")


def _short(text: str, limit: int) -> str:
    text = str(text or "")
    return text if len(text) <= limit else "…" + text[-(limit - 1):]


__all__ = ["ReportOptions", "build_report"]
