"""The ``lato`` command line: one subcommand per stage, each with --help."""

from __future__ import annotations

import argparse
import os
import sys

from pipeline.errors import AssetStatus

EXIT_ASSETS_FAILED = 3


def _add_normalize_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("curation filters and per-asset guards")
    g.add_argument("--min-faces", type=int, default=1, help="filter assets with fewer faces after cleaning (default 1)")
    g.add_argument("--max-faces", type=int, default=2_000_000, help="filter assets with more faces after cleaning (default 2,000,000)")
    g.add_argument("--max-components", type=int, default=None, help="filter assets with more connected components (default: no limit)")
    g.add_argument("--max-bytes", type=int, default=512 << 20, help="fail files larger than this without reading them (default 512 MiB)")
    g.add_argument("--timeout", type=float, default=300.0, help="per-asset time limit in seconds (default 300)")
    g.add_argument("--max-memory-gb", type=float, default=8.0, help="per-asset memory limit in GiB (default 8)")
    g.add_argument("--no-isolate", action="store_true", help="run assets in this process (no time/memory guard; for debugging)")
    _add_curation_options(p)
    p.add_argument("--max-failed", type=int, default=0,
                   help=f"exit {EXIT_ASSETS_FAILED} when more than this many assets fail (default 0; -1: never)")


class UsageError(ValueError):
    """A command-line option is out of range; exit 2 naming it, before any work starts."""


def _check(ok: bool, option: str, rule: str, value) -> None:
    if not ok:
        raise UsageError(f"{option} must be {rule} (got {value!r})")


def validate_options(args) -> None:
    """Every option of normalize / shards checked before any work (exit 2 naming the option)."""
    import math

    _check(args.min_faces >= 0, "--min-faces", ">= 0", args.min_faces)
    _check(args.max_faces >= 1, "--max-faces", ">= 1", args.max_faces)
    _check(args.max_components is None or args.max_components >= 1, "--max-components", ">= 1", args.max_components)
    _check(args.max_bytes > 0, "--max-bytes", "> 0", args.max_bytes)
    _check(math.isfinite(args.timeout) and args.timeout > 0, "--timeout", "a finite number of seconds > 0", args.timeout)
    _check(math.isfinite(args.max_memory_gb) and args.max_memory_gb > 0, "--max-memory-gb", "a finite number > 0", args.max_memory_gb)
    _check(args.max_failed >= -1, "--max-failed", ">= -1 (-1: never fail the run)", args.max_failed)
    _check(args.workers is None or args.workers >= 0, "--workers", ">= 0 (0 runs in this process)", args.workers)
    _check(getattr(args, "shard_bytes", 1) > 0, "--shard-bytes", "> 0", getattr(args, "shard_bytes", None))
    if getattr(args, "points", None) is None:
        return
    _check(args.points > 0, "--points", "> 0", args.points)
    _check(-(1 << 63) <= args.seed < (1 << 63), "--seed", "a 64-bit signed integer", args.seed)
    r = args.resolution
    _check(r > 0 and r & (r - 1) == 0, "--resolution", "a power of two", r)
    _check(0 <= args.levels <= 16 and (r << args.levels) <= 1 << 16, "--levels",
           ">= 0 with resolution * 2**levels <= 65536", args.levels)
    _check(math.isfinite(args.edge_fraction) and 0 <= args.edge_fraction < 1, "--edge-fraction", "in [0, 1)", args.edge_fraction)


def normalize_config(args):
    from pipeline.run.normalize import NormalizeConfig

    return NormalizeConfig(min_faces=args.min_faces, max_faces=args.max_faces, max_components=args.max_components,
                           max_bytes=args.max_bytes, timeout_s=args.timeout, max_memory_gb=args.max_memory_gb,
                           isolate=not args.no_isolate)


def _add_run_options(p: argparse.ArgumentParser, default_workers: int | None, run_folder: bool = True) -> None:
    g = p.add_argument_group("execution")
    wdefault = "one per core (a Dask LocalCluster)" if default_workers is None else "0: in this process"
    g.add_argument("--workers", type=int, default=default_workers,
                   help=f"Dask worker processes on a LocalCluster; 0 runs in this process (default: {wdefault})")
    g.add_argument("--scheduler", metavar="tcp://HOST:PORT", default=None,
                   help="run on an existing cluster started with `dask scheduler` / `dask worker` (output folder must be shared)")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    if not run_folder:  # a stage without a resumable run folder (lato lod)
        return
    g.add_argument("--retry-failed", action="store_true", help="process assets that failed in an earlier run again")
    g.add_argument("--shard-bytes", type=int, default=256 << 20, help="target bytes per output file (default 256 MiB)")
    g.add_argument("--force", action="store_true",
                   help="use --out even when it holds files a lato run did not write (never deleted) or the output of another stage")


def _check_inputs_exist(inputs: list[str]) -> None:
    """Refuse a missing input before a cluster is started for nothing."""
    from pipeline.io.inputs import InputError

    missing = [i for i in inputs if not os.path.exists(i)]
    if missing:
        raise InputError(f"input {missing[0]!r} does not exist (expected a mesh file, a folder or a manifest)")


def _run(args, sample) -> int:
    from pipeline.run.executors import make_executor
    from pipeline.run.normalize import preload
    from pipeline.run.outdir import check_out_dir
    from pipeline.run.runner import RunConfig, run

    _check_inputs_exist(args.inputs)
    config = RunConfig(normalize=normalize_config(args), sample=sample, shard_bytes=args.shard_bytes,
                       curation=curation_config(args))
    check_out_dir(args.out, writes_shards=sample is not None, force=args.force)  # before a cluster starts
    executor = make_executor(args.workers, args.scheduler, worker_setup=preload)
    try:
        if executor.dashboard:
            print(f"dask dashboard: {executor.dashboard}", flush=True)
        summary = run(args.inputs, args.out, config, executor, retry_failed=args.retry_failed, progress=not args.quiet,
                      force=args.force, input_format=args.input_format)
    finally:
        executor.close()
    print(summary.text())
    return _exit_code(summary.counts.get(AssetStatus.FAILED, 0), args.max_failed)


def cmd_normalize(args) -> int:
    validate_options(args)
    return _run(args, None)


def cmd_shards(args) -> int:
    from pipeline.format.codec import SampleConfig

    validate_options(args)
    if args.dry_run_filters:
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
        config = LodConfig(ratios=tuple(_values(args.ratios or "0.5,0.25", "--ratios")), min_faces=args.min_lod_faces,
                           normalize=normalize_config(args),
                           faces=tuple(_values(args.faces, "--faces")) if args.faces else ())
    except ValueError as err:
        raise UsageError(str(err)) from None
    _check_inputs_exist(args.inputs)
    executor = make_executor(args.workers, args.scheduler, worker_setup=preload)
    try:
        records = run_lod(args.inputs, args.out, config, executor, progress=not args.quiet)
    finally:
        executor.close()
    print(summary_text(records, args.out))
    failed = sum(r["status"] == AssetStatus.FAILED for r in records if not is_level(r))
    return _exit_code(failed, args.max_failed)


def cmd_verify(args) -> int:
    from pipeline.format.verify import verify

    problems = verify(args.dir)
    for p in problems:
        print(p)
    print("ok: every file matches the manifest" if not problems else f"{len(problems)} problem(s)")
    return 1 if problems else 0


def _exit_code(n_failed: int, max_failed: int) -> int:
    return EXIT_ASSETS_FAILED if max_failed >= 0 and n_failed > max_failed else 0


def cmd_show(args) -> int:
    from pipeline.format.show import show_asset

    arrays = show_asset(args.dir, args.asset_id, args.npz)
    for key, value in arrays.items():
        print(f"{key:20s} {str(value.shape):18s} {value.dtype}")
    print(f"wrote {args.npz}")
    return 0


def cmd_oracle(args) -> int:
    from pipeline.eval.oracle import format_table, run_oracle

    results, summary = run_oracle(args.dir, args.json, n_points=args.points, face_rule=args.face_rule)
    print(format_table(results, summary))
    if args.json:
        print(f"wrote {args.json}")
    return 0


def cmd_format(args) -> int:
    from pipeline.format.schema import SCHEMA_VERSION, format_doc

    print(f"schema_version {SCHEMA_VERSION}\n")
    print(format_doc())
    return 0


def cmd_report(args) -> int:
    from pipeline.report import ReportOptions, build_report

    options = ReportOptions(sample=args.sample, worst=args.worst, seed=args.seed, oracle_points=args.oracle_points,
                            oracle_json=args.oracle)
    info = build_report(args.dir, args.out, options)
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


# ---- flows (issue 11): heavy imports (torch, lato_model) stay inside the handlers


def _set_threads(args) -> None:
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)


def cmd_train_flow(args) -> int:
    from lato_model.train.flow import train_flow_from_manifest

    _set_threads(args)

    summary = train_flow_from_manifest(args.kind, args.manifest, args.vae, args.out, config=args.config,
                                       steps=args.steps, batch_size=args.batch_size, resume=args.resume,
                                       show_progress=not args.quiet, device=args.device,
                                       condition=args.condition)
    print(f"{summary['kind']} flow: {summary['steps_run']} steps run ({summary['steps']} in all), "
          f"final loss {summary['final_loss']:.4f}, {summary['sec_per_step']:.2f} s/step; run in {summary['out']}")
    return 0


def _sampler_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("sampler (Euler, rectified flow)")
    g.add_argument("--steps", type=int, default=25, help="Euler steps per flow (default 25)")
    g.add_argument("--shift", type=float, default=3.0, help="timestep shift s in t' = s t / (1 + (s - 1) t) (default 3)")
    g.add_argument("--guidance", type=float, default=3.0, help="classifier-free guidance w on c_v (default 3; 0: off)")
    g.add_argument("--device", default="cpu", help="torch device (default cpu)")
    g.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    g.add_argument("--face-rule", choices=("cycles", "caps"), default="caps",
                   help="faces from the decoded edges (pipeline.geometry.faces): every 3-cycle, or without K4 caps "
                        "(default caps)")


def cmd_generate(args) -> int:
    from lato_model.flow.generate import generate_command

    _set_threads(args)
    return generate_command(args)


def cmd_remesh(args) -> int:
    from pipeline.geometry.clean import clean_and_normalize
    from pipeline.io.load import load_asset

    from lato_model.flow.generate import remesh_command

    _set_threads(args)
    if not os.path.isfile(args.input):
        raise FileNotFoundError(f"input {args.input!r} does not exist (expected a mesh file)")
    raw = load_asset(args.input, max_bytes=args.max_bytes)
    mesh = clean_and_normalize(raw.vertices, raw.faces)
    return remesh_command(args, mesh.vertices, mesh.faces, mesh.center, mesh.scale)


def _add_flow_commands(sub) -> None:
    p = sub.add_parser("train-flow", help="train the structure or the latent (T-voxel) flow on a manifest",
                       description="Train a rectified flow from a `lato shards` run: `structure` (occupancy of the VAE's "
                                   "base grid) or `latent` (the frozen VAE's latents on the active voxels, conditioned on "
                                   "log n_vertices). Writes RUN/config.json, checkpoint.pt and log.csv; --resume continues "
                                   "exactly.")
    p.add_argument("kind", choices=("structure", "latent"))
    p.add_argument("--manifest", required=True, metavar="M", help="manifest.json of a `lato shards` run (or its folder)")
    p.add_argument("--vae", required=True, metavar="RUN",
                   help="VAE run folder (its base resolution and levels; the latent flow encodes with it). The "
                        "structure flow also takes a VAE config name (tiny, compact, paper)")
    p.add_argument("--out", required=True, metavar="RUN2", help="run folder to write")
    p.add_argument("--config", default="compact", help="flow config: tiny, compact, paper or a .json (default compact)")
    p.add_argument("--condition", choices=("vertices", "none"), default=None,
                   help="the flow's condition: c_v = log n_vertices, or none (unconditional). Default: the config's "
                        "(vertices for both). The paper conditions the structure flow on an image, not on c_v: "
                        "`structure --condition none` is the nearest we can train here")
    p.add_argument("--steps", type=int, default=None, help="optimiser steps in all (default: the config's)")
    p.add_argument("--batch-size", type=int, default=None, help="assets per step (default: the config's)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's; 1 is much faster on a busy shared CPU)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train_flow)

    p = sub.add_parser("generate", help="generate meshes: structure flow -> latent flow -> VAE decoder -> mesh files",
                       description="Sample N meshes conditioned on a vertex count and write DIR/generated-XX.obj|glb "
                                   "plus DIR/generated.jsonl (one JSON object per mesh: mesh, vertices, faces, components, "
                                   "watertight, seconds, target_vertices, ...).")
    p.add_argument("--vae", required=True, metavar="RUN")
    p.add_argument("--structure", required=True, metavar="RUN2", help="structure flow run")
    p.add_argument("--latent", required=True, metavar="RUN3", help="latent flow run")
    p.add_argument("--n", type=int, default=4, help="meshes to generate (default 4)")
    p.add_argument("--vertices", type=int, default=None, help="requested vertex count (default: unconditional)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first mesh; mesh i uses seed + i (default 0)")
    p.add_argument("--format", choices=("obj", "glb"), default="obj", help="mesh file format (default obj)")
    p.add_argument("--out", required=True, metavar="DIR")
    _sampler_options(p)
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("remesh", help="geometry-conditioned generation: a new mesh with about N vertices on an input's shape",
                       description="Voxelise INPUT (any format `lato normalize` reads) at the VAE's base resolution, "
                                   "generate T-voxel latents there with the latent flow conditioned on --vertices, decode "
                                   "with the VAE and write OUT in the input's units. Prints the Chamfer distance to the input.")
    p.add_argument("input", metavar="INPUT")
    p.add_argument("--vae", required=True, metavar="RUN")
    p.add_argument("--latent", required=True, metavar="RUN3", help="latent flow run")
    p.add_argument("--vertices", type=int, required=True, help="requested vertex count")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, metavar="OUT", help="output mesh file (.obj or .glb)")
    p.add_argument("--max-bytes", type=int, default=512 << 20, help="refuse larger input files (default 512 MiB)")
    p.add_argument("--metric-points", type=int, default=100_000,
                   help="surface points per side for the Chamfer distance to the input (default 100k, as the oracle)")
    _sampler_options(p)
    p.set_defaults(func=cmd_remesh)
# ---- end flows


# ---- VAE (issue 10): heavy imports (torch, lato_model) stay inside the handlers


def cmd_train_vae(args) -> int:
    import torch

    from lato_model.configs import load_config
    from lato_model.train.vae import CONFIG_FILE, train_vae

    if args.threads:
        torch.set_num_threads(args.threads)
    config = args.config or "compact"
    if args.init and not args.config:  # fine-tune in the init run's own architecture
        config = os.path.join(args.init, CONFIG_FILE)
        if not os.path.isfile(config):
            raise UsageError(f"--init {args.init} is not a VAE run folder (no {CONFIG_FILE})")
    cfg = load_config(config, steps=args.steps, batch_size=args.batch_size, lr=args.lr)
    model = train_vae(args.manifest, cfg, args.out, steps=args.steps, resume=args.resume, seed=args.seed,
                      num_workers=args.num_workers, device=args.device, show_progress=not args.quiet,
                      init=args.init)
    print(f"trained {cfg.name} VAE ({sum(p.numel() for p in model.parameters()):,} parameters); run in {args.out}")
    return 0


def cmd_reconstruct(args) -> int:
    import torch

    from lato_model.models.vae_reconstruct import reconstruct_run

    if args.threads:
        torch.set_num_threads(args.threads)
    summary = reconstruct_run(args.run, args.manifest, args.out, limit=args.limit, mesh_format=args.format,
                              device=args.device, n_points=args.metric_points, show_progress=not args.quiet)
    print(summary["table"])
    print(f"wrote {summary['assets']} meshes and {summary['metrics']}")
    return 0


def _add_vae_commands(sub) -> None:
    from lato_model.configs import available  # JSON files only: no torch at parser build time

    p = sub.add_parser("train-vae", help="train the T-Voxel VAE on a manifest",
                       description="Train the T-Voxel VAE from a `lato shards` run, read through the streaming loader. "
                                   "Writes RUN/config.json, checkpoint.pt (model, optimiser, scheduler, RNG, loader "
                                   "state) and log.csv; --resume continues exactly. Data-parallel: `torchrun "
                                   "--nproc_per_node N -m pipeline.cli train-vae ...` (gloo on CPU, nccl on GPUs).")
    p.add_argument("--manifest", required=True, metavar="M", help="manifest.json of a `lato shards` run (or its folder)")
    p.add_argument("--config", default=None,
                   help=f"VAE config: one of {', '.join(available())}, or a .json path (default compact; with "
                        f"--init, the init run's)")
    p.add_argument("--out", required=True, metavar="RUN", help="run folder to write")
    p.add_argument("--init", default=None, metavar="RUN0",
                   help="fine-tune: start from the weights of the VAE run RUN0 (a new optimiser, schedule and data "
                        "order; --steps, --lr and --batch-size apply as given)")
    p.add_argument("--steps", type=int, default=None, help="optimiser steps in all (default: the config's)")
    p.add_argument("--batch-size", type=int, default=None, help="assets per step per process (default: the config's)")
    p.add_argument("--lr", type=float, default=None, help="peak learning rate (default: the config's)")
    p.add_argument("--seed", type=int, default=0, help="weights and data-order seed (default 0)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--num-workers", type=int, default=0, help="DataLoader worker processes (default 0)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--device", default=None, help="torch device (default: cuda:LOCAL_RANK when available, else cpu)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train_vae)

    p = sub.add_parser("reconstruct", help="encode and decode assets with a trained VAE; mesh files and metrics",
                       description="Encode and decode each asset of a manifest with the VAE of RUN; write DIR/<asset>.obj "
                                   "(or .glb) and DIR/metrics.jsonl (vertex/edge precision, recall, F1 against the labels "
                                   "at the model's resolution; face recall/precision, CD-L1/L2, HD, NC against the clean "
                                   "mesh; and the labels-only oracle's figures beside them).")
    p.add_argument("run", metavar="RUN", help="run folder written by `lato train-vae`")
    p.add_argument("--manifest", required=True, metavar="M")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--limit", type=int, default=None, help="first N assets only (manifest order)")
    p.add_argument("--format", choices=("obj", "glb"), default="obj", help="mesh file format (default obj)")
    p.add_argument("--metric-points", type=int, default=100_000, help="surface samples per mesh for CD/HD/NC (default 100,000)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_reconstruct)
# ---- end VAE

def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lato", description="LATO-style mesh dataset pipeline.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("normalize", help="load, clean and normalize assets; write assets.parquet and meshes/",
                       description="Load every asset, clean it without requiring watertightness, normalize it into "
                                   "[-0.5, 0.5]^3 and write DIR/assets.parquet (one row per input) and DIR/meshes/.")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="mesh files, folders (recursive) or manifests (.jsonl/.csv/.parquet with a 'path' column)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    _add_normalize_options(p)
    _add_run_options(p, default_workers=0)
    p.set_defaults(func=cmd_normalize)

    p = sub.add_parser("shards", help="normalize, sample VDFs, build labels and write Parquet shards (on Dask)",
                       description="The whole data job: normalize -> VDF samples -> octree and edge labels -> "
                                   "DIR/shards/*.parquet, DIR/meshes/, DIR/assets.parquet and DIR/manifest.json. "
                                   "Resumable: run the same command again after an interruption.")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="mesh files, folders (recursive) or manifests")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    g = p.add_argument_group("samples and labels")
    g.add_argument("--points", type=int, default=819_200, help="VDF points per asset, K (default 819,200)")
    g.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    g.add_argument("--resolution", type=int, default=128, help="base voxel resolution R (default 128)")
    g.add_argument("--levels", type=int, default=3, help="octree levels L; finest grid R*2^L (default 3)")
    g.add_argument("--edge-fraction", type=float, default=0.0, help="fraction of points sampled on edges (default 0; LATO's edge mode uses 0.2)")
    g.add_argument("--edge-voxels", action="store_true", help="also store the explicit edge-voxel labels per level")
    g.add_argument("--no-samples", action="store_true",
                   help="store mesh and labels only, no VDF samples (about 100x smaller at K = 819,200); "
                        "train with StreamingMeshDataset(resample=True), which draws --points points per epoch")
    _add_normalize_options(p)
    _add_fidelity_filters(p)
    _add_run_options(p, default_workers=None)
    p.set_defaults(func=cmd_shards)

    p = sub.add_parser("lod", help="variants of every asset at other face counts (quadric edge collapse, edge splits) and a "
                                   "manifest for `lato shards`",
                       description="Normalize every asset and bring it to each --ratios share of its faces: below 1 by "
                                   "quadric edge collapse, above 1 (up to 4) by splitting its longest edges; write "
                                   "DIR/meshes/<asset id>-lod<percent>.ply (or, with --faces, to each of the same face counts: "
                                   "<asset id>-faces<count>.ply), DIR/lod.jsonl (one record per asset and level) "
                                   "and DIR/manifest.jsonl (the originals and their variants: the input of `lato shards`). "
                                   "The same shape at several vertex counts is what teaches the latent flow its "
                                   "vertex-count condition.")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="mesh files, folders (recursive) or manifests")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--ratios", default=None, metavar="LIST",
                   help="face-count ratios of the variants, comma-separated, each in (0, 1) (decimate) or (1, 4] "
                        "(split the longest edges) (default 0.5,0.25)")
    p.add_argument("--faces", default="", metavar="LIST",
                   help="absolute face counts instead of --ratios, comma-separated (e.g. 2000,1000,500,250): every "
                        "asset at each count it can reach (decimated below its own, edges split up to 4 times it), "
                        "so that the vertex count cannot be read off the shape; variants are <asset id>-faces<count>")
    p.add_argument("--min-lod-faces", type=int, default=64, help="no variant below this many faces (default 64)")
    _add_normalize_options(p)
    _add_run_options(p, default_workers=0, run_folder=False)
    p.set_defaults(func=cmd_lod)

    p = sub.add_parser("verify", help="check every file against the manifest",
                       description="Check every shard and mesh file against DIR/manifest.json (sha256, rows, row groups, schema); exit 1 naming any bad file.")
    p.add_argument("dir", metavar="DIR")
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("oracle", help="rebuild meshes from labels alone and measure them (the representation's ceiling)",
                       description="Rebuild every asset from its labels (finest vertex voxels -> positions, faces = "
                                   "3-cycles of the edge graph) and report face recall/precision, vertex-collision rate, "
                                   "Chamfer L1/L2, Hausdorff and normal consistency against the clean mesh.")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--json", metavar="PATH", default=None, help="write one JSON object per asset (JSON lines)")
    p.add_argument("--points", type=int, default=100_000, help="surface points per side for the distances (default 100k)")
    _add_face_rule_option(p)
    p.set_defaults(func=cmd_oracle)

    p = sub.add_parser("format", help="print the on-disk format: every table's columns, types and meaning",
                       description="Print the specification of assets.parquet, meshes/*.parquet and shards/*.parquet.")
    p.set_defaults(func=cmd_format)

    p = sub.add_parser("report", help="one self-contained HTML page about a run: counts, histograms, fidelity, gallery",
                       description="Write DIR's curation report: counts by status and the commonest failure reasons, "
                                   "histograms of size, topology and cost, the labels-only oracle's figures and each filter "
                                   "threshold's effect, the slowest and largest assets, a gallery of a seeded sample plus "
                                   "the worst by oracle recall, and the run's config and versions. One HTML file, images "
                                   "inline, no network needed.")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--out", required=True, metavar="HTML", help="the report file to write")
    p.add_argument("--sample", type=int, default=8, help="gallery: assets drawn at random (default 8)")
    p.add_argument("--worst", type=int, default=4, help="gallery: more assets, those with the lowest oracle face recall (default 4)")
    p.add_argument("--seed", type=int, default=0, help="seed of the gallery's draw (default 0)")
    p.add_argument("--oracle-points", type=int, default=100_000, help="surface points per side for the gallery's Chamfer distances (default 100k)")
    p.add_argument("--oracle", metavar="JSONL", default=None,
                   help="per-asset figures of `lato oracle DIR --json JSONL`: recall, precision and Chamfer distributions then cover every asset")
    p.add_argument("--screenshot", metavar="PNG", default=None,
                   help="also open the report in headless Chromium, check every image decoded and no console error, "
                        "and save a full-page screenshot (needs Debian's chromium and chromium-driver); exit 1 if a check fails")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("show", help="write one asset's arrays to an .npz file",
                       description="Write the arrays of ASSET_ID in DIR (vertices, faces, and what later stages stored) to an .npz.")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("asset_id", metavar="ASSET_ID")
    p.add_argument("--npz", required=True, metavar="PATH")
    p.set_defaults(func=cmd_show)
    _add_curation_commands(sub)
    _add_flow_commands(sub)
    _add_vae_commands(sub)
    return parser


# --------------------------------------------------------------------------------------------- curation (issue 12)


def _add_curation_options(p: argparse.ArgumentParser) -> None:
    from pipeline.io.objaverse import INPUT_FORMATS

    g = p.add_argument_group("inputs, licences and near-duplicates")
    g.add_argument("--input-format", choices=INPUT_FORMATS, default=None,
                   help="read INPUT as an Objaverse 1.0 root (glbs/, object-paths.json, metadata/) or an Objaverse-XL "
                        "metadata Parquet with local paths (default: detected)")
    g.add_argument("--licenses", metavar="LIST", default=None,
                   help="keep only these licences, comma-separated (e.g. cc-by-4.0,cc0-1.0); others end 'filtered: licence'")
    g.add_argument("--no-near-duplicates", action="store_true",
                   help="do not mark near-duplicates (same shape re-exported); exact duplicates are still marked")


def _add_fidelity_filters(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("fidelity filters (labels-only figures of the sample stage, in assets.parquet)")
    g.add_argument("--min-face-recall", type=float, default=None, help="filter assets whose oracle_face_recall is lower")
    g.add_argument("--min-face-precision", type=float, default=None, help="filter assets whose oracle_face_precision is lower")
    g.add_argument("--max-collision-rate", type=float, default=None, help="filter assets whose collision_rate is higher")
    g.add_argument("--dry-run-filters", action="store_true",
                   help="compute nothing: print what these thresholds would remove from the run already in --out")


def _add_face_rule_option(p: argparse.ArgumentParser) -> None:
    from pipeline.geometry.faces import DEFAULT_FACE_RULE, FACE_RULES

    p.add_argument("--face-rule", choices=FACE_RULES, default=DEFAULT_FACE_RULE,
                   help=f"faces from the edge graph: every 3-cycle ('cycles', the paper's) or 3-cycles minus K4 caps "
                        f"('caps'; default {DEFAULT_FACE_RULE})")


def curation_config(args):
    from pipeline.run.curate import CurationConfig

    licences = tuple(x for x in args.licenses.split(",") if x.strip()) if args.licenses is not None else None
    return CurationConfig(licenses=licences, near_duplicates=not args.no_near_duplicates,
                          min_face_recall=getattr(args, "min_face_recall", None),
                          min_face_precision=getattr(args, "min_face_precision", None),
                          max_collision_rate=getattr(args, "max_collision_rate", None))


def _values(text: str | None, option: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()] if text else []
    except ValueError:
        raise UsageError(f"{option} must be a comma-separated list of numbers (got {text!r})") from None


def cmd_filters(args, from_shards: bool = False) -> int:
    from pipeline.format import layout
    from pipeline.run.curate import filter_report, format_filter_report

    folder = args.out if from_shards else args.dir
    if from_shards:
        thresholds = {k: [v] for k in ("min_face_recall", "min_face_precision", "max_collision_rate")
                      if (v := getattr(args, k)) is not None}
    else:
        thresholds = {k: _values(getattr(args, k), "--" + k.replace("_", "-"))
                      for k in ("min_face_recall", "min_face_precision", "max_collision_rate")}
    records = layout.read_assets(folder)
    if not any(r.get("oracle_face_recall") is not None for r in records):
        raise ValueError(f"{folder}: no fidelity figures in assets.parquet (run `lato shards` first)")
    print(format_filter_report(filter_report(records, thresholds)))
    return 0


def cmd_attribution(args) -> int:
    from pipeline.run.attribution import write_attribution

    n = write_attribution(args.dir, args.out)
    print(f"wrote {args.out}: {n} assets")
    return 0


def _add_curation_commands(sub) -> None:
    p = sub.add_parser("filters", help="what each fidelity threshold would remove from a finished run (computes nothing)",
                       description="Read DIR/assets.parquet and print, per threshold, the assets and faces it removes and "
                                   "the worst decile (p10) of face recall and precision in what remains.")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--min-face-recall", metavar="LIST", default="0.9,0.95,0.99", help="thresholds, comma-separated (default 0.9,0.95,0.99)")
    p.add_argument("--min-face-precision", metavar="LIST", default="0.95,0.99,0.995", help="(default 0.95,0.99,0.995)")
    p.add_argument("--max-collision-rate", metavar="LIST", default="0.01,0.05,0.1", help="(default 0.01,0.05,0.1)")
    p.set_defaults(func=cmd_filters)

    p = sub.add_parser("attribution", help="list every ok asset's uid, name or source and licence (CC-BY attribution)",
                       description="Write the attribution list of a dataset folder: one entry per ok asset with its uid, "
                                   "name (or source) and licence, as Markdown (.md) or CSV (.csv).")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--out", required=True, metavar="PATH", help="ATTRIBUTION.md or .csv")
    p.set_defaults(func=cmd_attribution)


def main(argv: list[str] | None = None) -> int:
    from pipeline.io.inputs import InputError

    from pipeline.run.outdir import OutDirError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (InputError, OutDirError, FileNotFoundError, KeyError, ValueError) as err:
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"lato {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
