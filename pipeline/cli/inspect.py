"""Inspection commands: show, format, oracle, filters, report, attribution."""

from __future__ import annotations

from pipeline.cli.options import (
    add_face_rule_option,
    add_storage_options,
    non_negative_int,
    number_list,
    parse_values,
    positive_int,
    seed,
    storage_options,
)


def _dataset(args, folder: str):
    """The dataset folder ``folder`` as a Store (an fsspec URL with the command's storage options)."""
    from pipeline.format.storage import open_output

    return open_output(folder, storage_options(args))


def cmd_show(args) -> int:
    from pipeline.format.show import show_asset

    arrays = show_asset(_dataset(args, args.dir), args.asset_id, args.npz)
    for key, value in arrays.items():
        print(f"{key:20s} {str(value.shape):18s} {value.dtype}")
    print(f"wrote {args.npz}")
    return 0


def cmd_format(args) -> int:
    from pipeline.format.schema import SCHEMA_VERSION, format_doc

    print(f"schema_version {SCHEMA_VERSION}\n")
    print(format_doc())
    return 0


def cmd_oracle(args) -> int:
    from pipeline.eval.oracle import format_table, run_oracle

    results, summary = run_oracle(_dataset(args, args.dir), args.json, n_points=args.points,
                                  face_rule=args.face_rule)
    print(format_table(results, summary))
    if args.json:
        print(f"wrote {args.json}")
    return 0


def cmd_filters(args, from_shards: bool = False) -> int:
    from pipeline.eval.fidelity import FIDELITY_RULES
    from pipeline.format import layout
    from pipeline.run.curate import filter_report, format_filter_report

    folder = args.out if from_shards else args.dir
    if from_shards:
        thresholds = {r.field: [v] for r in FIDELITY_RULES if (v := getattr(args, r.field)) is not None}
    else:
        thresholds = {r.field: parse_values(getattr(args, r.field), r.option) for r in FIDELITY_RULES}
    records = layout.read_assets(_dataset(args, folder))
    if not any(r.get("oracle_face_recall") is not None for r in records):
        raise ValueError(f"{_dataset(args, folder).url}: no fidelity figures in assets.parquet (run `lato shards` "
                         "first)")
    print(format_filter_report(filter_report(records, thresholds)))
    return 0


def cmd_report(args) -> int:
    from pipeline.report import ReportOptions, build_report

    options = ReportOptions(sample=args.sample, worst=args.worst, seed=args.seed, oracle_points=args.oracle_points,
                            oracle_json=args.oracle)
    info = build_report(_dataset(args, args.dir), args.out, options)
    print(f"wrote {info['path']}: {info['bytes'] / 2**20:.1f} MiB, {info['images']} images, {info['assets']:,} assets, "
          f"{info['gallery']} in the gallery, {info['seconds']:.1f} s")
    if args.screenshot:
        from pipeline.report.browser import check_page

        check = check_page(args.out, args.screenshot)
        print(f"chromium: {check.images} images, {len(check.broken)} not decoded, {len(check.console_errors)} console "
              f"error(s); screenshot {check.screenshot}")
        for line in check.broken + check.console_errors:
            print(f"  {line}")
        return 0 if check.ok else 1
    return 0


def cmd_attribution(args) -> int:
    from pipeline.run.attribution import write_attribution

    n = write_attribution(_dataset(args, args.dir), args.out)
    print(f"wrote {args.out}: {n} assets")
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("show", help="write one asset's arrays to an .npz file",
                       description="Write the arrays of ASSET_ID in DIR (vertices, faces, and what later stages "
                                   "stored) to an .npz.")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("asset_id", metavar="ASSET_ID")
    p.add_argument("--npz", required=True, metavar="PATH")
    add_storage_options(p)
    p.set_defaults(func=cmd_show)

    p = sub.add_parser("format", help="print the on-disk format: every table's columns, types and meaning",
                       description="Print the specification of assets.parquet, meshes/*.parquet and "
                                   "shards/*.parquet.")
    p.set_defaults(func=cmd_format)

    p = sub.add_parser("oracle",
                       help="rebuild meshes from labels alone and measure them (the representation's ceiling)",
                       description="Rebuild every asset from its labels (finest vertex voxels -> positions, faces = "
                                   "3-cycles of the edge graph) and report face recall/precision, vertex-collision "
                                   "rate, Chamfer L1/L2, Hausdorff and normal consistency against the clean mesh.")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--json", metavar="PATH", default=None, help="write one JSON object per asset (JSON lines)")
    p.add_argument("--points", type=positive_int, default=100_000,
                   help="surface points per side for the distances (default 100k)")
    add_face_rule_option(p)
    add_storage_options(p)
    p.set_defaults(func=cmd_oracle)

    p = sub.add_parser("filters",
                       help="what each fidelity threshold would remove from a finished run (computes nothing)",
                       description="Read DIR/assets.parquet and print, per threshold, the assets and faces it "
                                   "removes and the worst decile (p10) of face recall and precision in what remains.")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--min-face-recall", type=number_list(0, 1), metavar="LIST", default="0.9,0.95,0.99",
                   help="thresholds, comma-separated (default 0.9,0.95,0.99)")
    p.add_argument("--min-face-precision", type=number_list(0, 1), metavar="LIST", default="0.95,0.99,0.995",
                   help="(default 0.95,0.99,0.995)")
    p.add_argument("--max-collision-rate", type=number_list(0, 1), metavar="LIST", default="0.01,0.05,0.1",
                   help="(default 0.01,0.05,0.1)")
    add_storage_options(p)
    p.set_defaults(func=cmd_filters)

    p = sub.add_parser("report", help="one self-contained HTML page about a run: counts, histograms, fidelity, gallery",
                       description="Write DIR's curation report: counts by status and the commonest failure reasons, "
                                   "histograms of size, topology and cost, the labels-only oracle's figures and each "
                                   "filter threshold's effect, the slowest and largest assets, a gallery of a seeded "
                                   "sample plus the worst by oracle recall, and the run's config and versions. One "
                                   "HTML file, images inline, no network needed.")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--out", required=True, metavar="HTML", help="the report file to write")
    p.add_argument("--sample", type=non_negative_int, default=8, help="gallery: assets drawn at random (default 8)")
    p.add_argument("--worst", type=non_negative_int, default=4,
                   help="gallery: more assets, those with the lowest oracle face recall (default 4)")
    p.add_argument("--seed", type=seed, default=0, help="seed of the gallery's draw (default 0)")
    p.add_argument("--oracle-points", type=positive_int, default=100_000,
                   help="surface points per side for the gallery's Chamfer distances (default 100k)")
    p.add_argument("--oracle", metavar="JSONL", default=None,
                   help="per-asset figures of `lato oracle DIR --json JSONL`: recall, precision and Chamfer "
                        "distributions then cover every asset")
    p.add_argument("--screenshot", metavar="PNG", default=None,
                   help="also open the report in headless Chromium, check every image decoded and no console error, "
                        "and save a full-page screenshot (needs Debian's chromium and chromium-driver); "
                        "exit 1 if a check fails")
    add_storage_options(p)
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("attribution", help="list every ok asset's uid, name or source and licence (CC-BY attribution)",
                       description="Write the attribution list of a dataset folder: one entry per ok asset with its "
                                   "uid, name (or source) and licence, as Markdown (.md) or CSV (.csv).")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--out", required=True, metavar="PATH", help="ATTRIBUTION.md or .csv")
    add_storage_options(p)
    p.set_defaults(func=cmd_attribution)
