"""Data commands: normalize, shards, lod, verify."""

from __future__ import annotations

from pipeline.cli.options import (
    UsageError,
    add_fidelity_filters,
    add_normalize_options,
    add_run_options,
    add_storage_options,
    check_inputs_exist,
    curation_config,
    exit_code,
    normalize_config,
    number_list,
    parse_values,
    positive_int,
    power_of_two,
    real,
    signed_seed,
    storage_options,
    validate_options,
    whole,
)
from pipeline.errors import AssetStatus


def _run(args, sample) -> int:
    from pipeline.format.storage import open_output
    from pipeline.run.executors import make_executor
    from pipeline.run.normalize import preload
    from pipeline.run.outdir import check_out_dir
    from pipeline.run.runner import RunConfig, run

    check_inputs_exist(args.inputs)
    config = RunConfig(normalize=normalize_config(args), sample=sample, shard_bytes=args.shard_bytes,
                       curation=curation_config(args))
    out = open_output(args.out, storage_options(args))
    check_out_dir(out, writes_shards=sample is not None, force=args.force)  # before a cluster starts
    executor = make_executor(args.workers, args.scheduler, worker_setup=preload)
    try:
        if executor.dashboard:
            print(f"dask dashboard: {executor.dashboard}", flush=True)
        summary = run(args.inputs, out, config, executor, retry_failed=args.retry_failed, progress=not args.quiet,
                      force=args.force, input_format=args.input_format)
    finally:
        executor.close()
    print(summary.text())
    return exit_code(summary.counts.get(AssetStatus.FAILED, 0), args.max_failed)


def cmd_normalize(args) -> int:
    validate_options(args)
    return _run(args, None)


def cmd_shards(args) -> int:
    from pipeline.run.sample import SampleConfig

    validate_options(args)
    if args.dry_run_filters:
        from pipeline.cli.inspect import cmd_filters

        return cmd_filters(args, from_shards=True)
    sample = SampleConfig(n_points=args.points, seed=args.seed, base_resolution=args.resolution, levels=args.levels,
                          edge_fraction=args.edge_fraction, edge_voxels=args.edge_voxels,
                          samples=not args.no_samples)
    return _run(args, sample)


def cmd_lod(args) -> int:
    from pipeline.run.executors import make_executor
    from pipeline.run.lod import LodConfig, is_level, run_lod, summary_text
    from pipeline.run.normalize import preload

    validate_options(args)
    try:  # LodConfig checks --ratios and --min-lod-faces, naming them
        if args.faces and args.ratios:
            raise ValueError("give --ratios or --faces, not both")
        config = LodConfig(ratios=tuple(parse_values(args.ratios or "0.5,0.25", "--ratios")),
                           min_faces=args.min_lod_faces,
                           normalize=normalize_config(args),
                           faces=tuple(parse_values(args.faces, "--faces")) if args.faces else ())
    except ValueError as err:
        raise UsageError(str(err)) from None
    check_inputs_exist(args.inputs)
    executor = make_executor(args.workers, args.scheduler, worker_setup=preload)
    try:
        records = run_lod(args.inputs, args.out, config, executor, progress=not args.quiet)
    finally:
        executor.close()
    print(summary_text(records, args.out))
    failed = sum(r["status"] == AssetStatus.FAILED for r in records if not is_level(r))
    return exit_code(failed, args.max_failed)


def cmd_verify(args) -> int:
    from pipeline.format.verify import verify

    problems = verify(args.dir, storage_options(args))
    for p in problems:
        print(p)
    print("ok: every file matches the manifest" if not problems else f"{len(problems)} problem(s)")
    return 1 if problems else 0


def add_commands(sub) -> None:
    p = sub.add_parser("normalize", help="load, clean and normalize assets; write assets.parquet and meshes/",
                       description="Load every asset, clean it without requiring watertightness, normalize it into "
                                   "[-0.5, 0.5]^3 and write DIR/assets.parquet (one row per input) and DIR/meshes/.")
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="mesh files, folders (recursive) or manifests (.jsonl/.csv/.parquet with a 'path' column)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder, or an fsspec URL (s3://bucket/prefix)")
    add_normalize_options(p)
    add_run_options(p, default_workers=0)
    add_storage_options(p)
    p.set_defaults(func=cmd_normalize)

    p = sub.add_parser("shards", help="normalize, sample VDFs, build labels and write Parquet shards (on Dask)",
                       description="The whole data job: normalize -> VDF samples -> octree and edge labels -> "
                                   "DIR/shards/*.parquet, DIR/meshes/, DIR/assets.parquet and DIR/manifest.json. "
                                   "Resumable: run the same command again after an interruption.")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="mesh files, folders (recursive) or manifests")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder, or an fsspec URL (s3://bucket/prefix)")
    g = p.add_argument_group("samples and labels")
    g.add_argument("--points", type=positive_int, default=819_200, help="VDF points per asset, K (default 819,200)")
    g.add_argument("--seed", type=signed_seed, default=0, help="sampling seed (default 0)")
    g.add_argument("--resolution", type=power_of_two, default=128, help="base voxel resolution R (default 128)")
    g.add_argument("--levels", type=whole(0, 16), default=3, help="octree levels L; finest grid R*2^L (default 3)")
    g.add_argument("--edge-fraction", type=real(0, below=1), default=0.0,
                   help="fraction of points sampled on edges (default 0; LATO's edge mode uses 0.2)")
    g.add_argument("--edge-voxels", action="store_true", help="also store the explicit edge-voxel labels per level")
    g.add_argument("--no-samples", action="store_true",
                   help="store mesh and labels only, no VDF samples (about 100x smaller at K = 819,200); "
                        "train with StreamingMeshDataset(resample=True), which draws --points points per epoch")
    add_normalize_options(p)
    add_fidelity_filters(p)
    add_run_options(p, default_workers=None)
    add_storage_options(p)
    p.set_defaults(func=cmd_shards)

    p = sub.add_parser("lod", help="variants of every asset at other face counts (quadric edge collapse, edge splits) "
                                   "and a manifest for `lato shards`",
                       description="Normalize every asset and bring it to each --ratios share of its faces: below 1 by "
                                   "quadric edge collapse, above 1 (up to 4) by splitting its longest edges (or, with "
                                   "--faces, to each of the same face counts); write each variant (id <asset id>-lod"
                                   "<percent> or <asset id>-faces<count>) to DIR/meshes/<hash of its id>.ply, "
                                   "DIR/lod.jsonl (one record per asset and level, with its file) and "
                                   "DIR/manifest.jsonl (the originals and their variants: the input of `lato shards`). "
                                   "Resumable: run the same command again after an interruption. "
                                   "The same shape at several vertex counts is what teaches the latent flow its "
                                   "vertex-count condition.")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="mesh files, folders (recursive) or manifests")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--ratios", type=number_list(above=0), default=None, metavar="LIST",
                   help="face-count ratios of the variants, comma-separated, each in (0, 1) (decimate) or (1, 4] "
                        "(split the longest edges) (default 0.5,0.25)")
    p.add_argument("--faces", type=number_list(1, (1 << 31) - 1, whole=True), default="", metavar="LIST",
                   help="absolute face counts instead of --ratios, comma-separated (e.g. 2000,1000,500,250): every "
                        "asset at each count it can reach (decimated below its own, edges split up to 4 times it), "
                        "so that the vertex count cannot be read off the shape; variants are <asset id>-faces<count>")
    p.add_argument("--min-lod-faces", type=positive_int, default=64,
                   help="no variant below this many faces (default 64)")
    add_normalize_options(p)
    add_run_options(p, default_workers=0, run_folder=False)
    p.set_defaults(func=cmd_lod)

    p = sub.add_parser("verify", help="check every file against the manifest",
                       description="Check every shard and mesh file against DIR/manifest.json (sha256, rows, row "
                                   "groups, schema); exit 1 naming any bad file. DIR may be an fsspec URL "
                                   "(s3://bucket/prefix).")
    p.add_argument("dir", metavar="DIR")
    add_storage_options(p)
    p.set_defaults(func=cmd_verify)
