"""Model commands: train-vae, train-flow, reconstruct, generate, remesh.

Heavy imports (torch, lato_model) stay inside the handlers, so building the parser stays light.
"""

from __future__ import annotations

import argparse
import os

from pipeline.cli.options import (
    UsageError,
    add_face_rule_option,
    add_storage_options,
    non_negative_int,
    positive_int,
    positive_real,
    real,
    seed,
    set_threads,
    storage_options,
    whole,
)


def cmd_train_vae(args) -> int:
    from lato_model.train.vae import CONFIG_FILE, train_vae

    set_threads(args)
    if args.init and not args.config and not os.path.isfile(os.path.join(args.init, CONFIG_FILE)):
        raise UsageError(f"--init {args.init} is not a VAE run folder (no {CONFIG_FILE})")
    # no --config: a resumed run's own, else the init run's, else compact; --seed's default 0 for a new run
    seed = args.seed if args.seed is not None or args.resume else 0
    model = train_vae(args.manifest, args.config, args.out, steps=args.steps, batch_size=args.batch_size,
                      accumulate=args.accumulate, lr=args.lr, resume=args.resume, seed=seed,
                      num_workers=args.num_workers, device=args.device, show_progress=not args.quiet, init=args.init,
                      precision=args.precision, compile=args.compile, storage_options=storage_options(args))
    print(f"trained {model.config.name} VAE ({sum(p.numel() for p in model.parameters()):,} parameters); "
          f"run in {args.out}")
    return 0


def cmd_train_flow(args) -> int:
    from lato_model.train.flow import train_flow_from_args

    set_threads(args)
    if args.kind == "latent" and args.manifest:
        raise UsageError("the latent flow trains on a latent set, not on a dataset: encode it first with `lato encode "
                         "--vae RUN --data M --out LATENTS`, then give --latents LATENTS (and no --manifest)")
    if args.kind == "structure" and args.latents:
        raise UsageError("the structure flow trains on a dataset's active voxels: give --manifest M and --vae RUN, "
                         "not --latents")
    result = train_flow_from_args(args.kind, args.out, manifest=args.manifest, vae=args.vae, latents=args.latents,
                                  config=args.config, steps=args.steps, batch_size=args.batch_size,
                                  resume=args.resume, show_progress=not args.quiet, device=args.device,
                                  condition=args.condition, num_workers=args.num_workers,
                                  storage_options=storage_options(args), accumulate=args.accumulate,
                                  precision=args.precision, compile=args.compile)
    print(f"{result.what}: {result.steps_run} steps run ({result.steps} in all), final loss {result.final_loss:.4f}, "
          f"{result.sec_per_step:.2f} s/step; run in {result.out_dir}")
    return 0


def cmd_encode(args) -> int:
    from lato_model.infer.encode import EncodeOptions, encode_dataset

    devices = tuple(d.strip() for d in (args.devices or "").split(",") if d.strip())
    if devices and (args.workers or args.scheduler):
        raise UsageError("--devices runs one process per device; leave --workers and --scheduler out")
    options = EncodeOptions(args.vae, args.data, args.out, workers=args.workers, scheduler=args.scheduler,
                            devices=devices, threads=args.threads, storage_options=storage_options(args),
                            show_progress=not args.quiet)
    summary = encode_dataset(options)
    for s in summary["skipped"]:
        print(f"skipped {s['asset_id'] or '-'}: {s['reason']}")
    for f in summary["failed"]:
        print(f"FAILED {f['shard']}: {f['reason']}")
    done = (f"wrote {summary['manifest']}" if summary["manifest"] else
            f"{len(summary['failed'])} shard(s) failed; no manifest written (run the same command again to retry)")
    print(f"encoded {summary['assets']} assets ({summary['pieces_run']} shard(s) encoded, {summary['pieces_reused']} "
          f"reused, {len(summary['skipped'])} skipped) in {summary['seconds']:.1f} s; {done}")
    return 1 if summary["failed"] else 0


def cmd_reconstruct(args) -> int:
    from lato_model.infer.reconstruct import ReconstructOptions, reconstruct_run

    set_threads(args)
    options = ReconstructOptions(args.manifest, args.out, limit=args.limit, mesh_format=args.format,
                                 device=args.device, n_points=args.metric_points, face_rule=args.face_rule,
                                 show_progress=not args.quiet)
    summary = reconstruct_run(args.run, options)
    print(summary["table"])
    print(f"wrote {summary['assets']} meshes and {summary['metrics']}")
    return 0


def _sampler_config(args):
    from lato_model.flow.sampler import SamplerConfig

    return SamplerConfig(steps=args.steps, shift=args.shift, guidance=args.guidance)


def cmd_generate(args) -> int:
    from lato_model.infer.generate import GENERATED_FILE, GenerateOptions, generate_to_folder

    set_threads(args)
    options = GenerateOptions(args.vae, args.structure, args.latent, args.out, n=args.n, vertices=args.vertices,
                              seed=args.seed, mesh_format=args.format, sampler=_sampler_config(args),
                              device=args.device, face_rule=args.face_rule)

    def report(name: str, rec: dict) -> None:
        print(f"{name}: {rec['vertices']} vertices, {rec['faces']} faces, {rec['components']} components, "
              f"watertight {rec['watertight']}, {rec['seconds']:.2f} s"
              + ("" if rec["valid"] else f"  NOT WRITTEN: {'; '.join(rec['problems'])}"), flush=True)

    records = generate_to_folder(options, on_mesh=report)
    bad = sum(not r["valid"] for r in records)
    print(f"wrote {options.n - bad} mesh(es) and {os.path.join(options.out, GENERATED_FILE)}"
          + (f"; {bad} invalid" if bad else ""))
    return 1 if bad else 0


def cmd_remesh(args) -> int:
    from lato_model.infer.generate import RemeshOptions, remesh_to_file
    from pipeline.geometry.clean import clean_and_normalize
    from pipeline.io.load import load_asset

    set_threads(args)
    if not os.path.isfile(args.input):
        raise FileNotFoundError(f"input {args.input!r} does not exist (expected a mesh file)")
    options = RemeshOptions(args.vae, args.latent, args.out, args.vertices, seed=args.seed,
                            sampler=_sampler_config(args), device=args.device, face_rule=args.face_rule,
                            metric_points=args.metric_points)
    raw = load_asset(args.input, max_bytes=args.max_bytes)
    mesh = clean_and_normalize(raw.vertices, raw.faces)
    rec, d = remesh_to_file(options, mesh.vertices, mesh.faces, mesh.center, mesh.scale)
    if d is None:
        print(f"lato remesh: the generated mesh is invalid ({'; '.join(rec['problems'])}); nothing written")
        return 1
    print(f"wrote {options.out}: {rec['vertices']} vertices (requested {options.vertices}), {rec['faces']} faces, "
          f"{rec['components']} components, watertight {rec['watertight']}, {rec['seconds']:.2f} s; "
          f"Chamfer L1 {d['cd_l1']:.4f} / L2 {d['cd_l2']:.5f} to the input (normalised units)")
    return 0


def _sampler_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("sampler (Euler, rectified flow)")
    g.add_argument("--steps", type=positive_int, default=25, help="Euler steps per flow (default 25)")
    g.add_argument("--shift", type=positive_real, default=3.0,
                   help="timestep shift s in t' = s t / (1 + (s - 1) t) (default 3)")
    g.add_argument("--guidance", type=real(0), default=3.0,
                   help="classifier-free guidance w on c_v (default 3; 0: off)")
    g.add_argument("--device", default="cpu", help="torch device (default cpu)")
    g.add_argument("--threads", type=positive_int, default=None, help="torch CPU threads (default: torch's)")
    from pipeline.geometry.faces import DEFAULT_FACE_RULE, FACE_RULES

    g.add_argument("--face-rule", choices=FACE_RULES, default=DEFAULT_FACE_RULE,
                   help="faces from the decoded edges (pipeline.geometry.faces): every 3-cycle, or without K4 caps "
                        f"(default {DEFAULT_FACE_RULE})")


def add_trainer_options(p: argparse.ArgumentParser) -> None:
    """``--precision``, ``--compile`` (how the loop runs: ``Trainer``'s ``precision`` and ``compile``)
    and ``--accumulate`` (the config's ``optimisation.accumulate``, refused on --resume when it differs)."""
    g = p.add_argument_group("trainer")
    g.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                   help="fp32, or bf16: the forward and loss under bfloat16 autocast, the weights and optimiser "
                        "float32 (default fp32; a resume may change it)")
    g.add_argument("--compile", action="store_true",
                   help="run the model through torch.compile (dynamic shapes; on CPU it needs a C++ compiler; the "
                        "first steps are slow while it compiles; checkpoints stay plain)")
    g.add_argument("--accumulate", type=positive_int, default=None, metavar="N",
                   help="micro-batches per optimiser step, their gradients summed: a step sees N x --batch-size "
                        "assets per process (default: the config's, 1)")


def add_commands(sub) -> None:
    from lato_model.configs import available  # JSON files only: no torch at parser build time

    p = sub.add_parser(
        "train-vae", help="train the T-Voxel VAE on a manifest",
        description="Train the T-Voxel VAE from a `lato shards` run, read through the streaming loader. Writes "
                    "RUN/config.json, checkpoint.pt (model, optimiser, scheduler, RNG, loader state) and log.csv; "
                    "--resume continues exactly. Data-parallel: `torchrun --nproc_per_node N -m pipeline.cli "
                    "train-vae ...` (gloo on CPU, nccl on GPUs).")
    p.add_argument("--manifest", required=True, metavar="M",
                   help="manifest.json of a `lato shards` run (or its folder)")
    p.add_argument("--config", default=None,
                   help=f"VAE config: one of {', '.join(available())}, or a .json path (default compact; with "
                        f"--init, the init run's; with --resume, the run's own)")
    p.add_argument("--out", required=True, metavar="RUN", help="run folder to write")
    p.add_argument("--init", default=None, metavar="RUN0",
                   help="fine-tune: start from the weights of the VAE run RUN0 (a new optimiser, schedule and data "
                        "order; --steps, --lr and --batch-size apply as given)")
    p.add_argument("--steps", type=positive_int, default=None, help="optimiser steps in all (default: the config's)")
    p.add_argument("--batch-size", type=positive_int, default=None,
                   help="assets per step per process (default: the config's)")
    p.add_argument("--lr", type=positive_real, default=None, help="peak learning rate (default: the config's)")
    p.add_argument("--seed", type=seed, default=None, help="weights and data-order seed (default 0)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its checkpoint, with its saved config: --steps may re-span "
                        "the schedule, any other option that differs from the run's is refused")
    p.add_argument("--num-workers", type=non_negative_int, default=0, help="DataLoader worker processes (default 0)")
    p.add_argument("--threads", type=positive_int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--device", default=None,
                   help="torch device (default: cuda:LOCAL_RANK when available, else cpu)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_trainer_options(p)
    add_storage_options(p)
    p.set_defaults(func=cmd_train_vae)

    p = sub.add_parser(
        "encode", help="encode a dataset with a trained VAE into a latent set (the latent flow's data)",
        description="Encode every ok asset of a `lato shards` run with the frozen VAE of RUN: OUT/latents/*.parquet "
                    "(the posterior's mean and log-variance per active voxel, with coordinates, asset id and vertex "
                    "count; one file per shard of the dataset) and OUT/latents.json (the VAE's config, checkpoint "
                    "step and sha256, checksums, the per-channel latent statistics). Resumable: the same command "
                    "after an interruption encodes only what is not done. The files are the same whatever "
                    "--workers or --devices.")
    p.add_argument("--vae", required=True, metavar="RUN", help="VAE run folder (`lato train-vae`)")
    p.add_argument("--data", required=True, metavar="DIR",
                   help="the dataset: a `lato shards` --out folder or its manifest.json (a path or an fsspec URL)")
    p.add_argument("--out", required=True, metavar="OUT", help="latent set folder to write (a path or an fsspec URL)")
    g = p.add_argument_group("execution")
    g.add_argument("--workers", type=whole(0, rule=">= 0 (0 runs in this process)"), default=0,
                   help="Dask worker processes on a LocalCluster, each encoding whole shards; 0 runs in this process "
                        "(default 0)")
    g.add_argument("--scheduler", metavar="tcp://HOST:PORT", default=None,
                   help="encode on an existing cluster started with `dask scheduler` / `dask worker` (torch on the "
                        "workers: the `torch` extra)")
    g.add_argument("--devices", metavar="cuda:0,cuda:1", default=None,
                   help="one process per device, each taking the next shard as it finishes one")
    g.add_argument("--threads", type=positive_int, default=1,
                   help="torch threads per process (default 1: the workers are the parallelism)")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    add_storage_options(p)
    p.set_defaults(func=cmd_encode)

    p = sub.add_parser(
        "reconstruct", help="encode and decode assets with a trained VAE; mesh files and metrics",
        description="Encode and decode each asset of a manifest with the VAE of RUN; write DIR/<asset>.obj (or .glb) "
                    "and DIR/metrics.jsonl (vertex/edge precision, recall, F1 against the labels at the model's "
                    "resolution; face recall/precision, CD-L1/L2, HD, NC against the clean mesh; and the labels-only "
                    "oracle's figures beside them).")
    p.add_argument("run", metavar="RUN", help="run folder written by `lato train-vae`")
    p.add_argument("--manifest", required=True, metavar="M")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--limit", type=positive_int, default=None, help="first N assets only (manifest order)")
    p.add_argument("--format", choices=("obj", "glb"), default="obj", help="mesh file format (default obj)")
    p.add_argument("--metric-points", type=positive_int, default=100_000,
                   help="surface samples per mesh for CD/HD/NC (default 100,000)")
    p.add_argument("--threads", type=positive_int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_face_rule_option(p)
    p.set_defaults(func=cmd_reconstruct)

    p = sub.add_parser(
        "train-flow", help="train the structure flow on a dataset, or the latent (T-voxel) flow on a latent set",
        description="Train a rectified flow, its data streamed through the loader: `structure` (occupancy of the "
                    "VAE's base grid, from a `lato shards` run: --manifest and --vae) or `latent` (the frozen VAE's "
                    "latents on the active voxels, conditioned on log n_vertices, from a latent set of `lato "
                    "encode`: --latents). Writes RUN/config.json, checkpoint.pt and log.csv; --resume continues "
                    "exactly. Data-parallel: `torchrun --nproc_per_node N -m pipeline.cli train-flow ...`.")
    p.add_argument("kind", choices=("structure", "latent"))
    p.add_argument("--manifest", default=None, metavar="M",
                   help="structure: manifest.json of a `lato shards` run (or its folder; a path or an fsspec URL)")
    p.add_argument("--latents", default=None, metavar="LATENTS",
                   help="latent: a latent set made by `lato encode` (its folder or latents.json; a path or a URL)")
    p.add_argument("--vae", default=None, metavar="RUN",
                   help="structure: the VAE run folder whose base resolution and levels it works at, or a VAE config "
                        "name (tiny, compact, paper). latent: optional, checked to be the set's VAE")
    p.add_argument("--out", required=True, metavar="RUN2", help="run folder to write")
    p.add_argument("--config", default=None,
                   help="flow config: tiny, compact, paper or a .json (default compact; with --resume, the run's own)")
    p.add_argument("--condition", choices=("vertices", "none"), default=None,
                   help="the flow's condition: c_v = log n_vertices, or none (unconditional). Default: the config's "
                        "(vertices for both). The paper conditions the structure flow on an image, not on c_v: "
                        "`structure --condition none` is the nearest we can train here")
    p.add_argument("--steps", type=positive_int, default=None, help="optimiser steps in all (default: the config's)")
    p.add_argument("--batch-size", type=positive_int, default=None, help="assets per step (default: the config's)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its checkpoint, with its saved config: --steps may re-span "
                        "the schedule, any other option that differs from the run's is refused")
    p.add_argument("--num-workers", type=non_negative_int, default=0, help="DataLoader worker processes (default 0)")
    p.add_argument("--device", default=None,
                   help="torch device (default: cuda:LOCAL_RANK when available, else cpu)")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="torch CPU threads (default: torch's; 1 is much faster on a busy shared CPU)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_trainer_options(p)
    add_storage_options(p)
    p.set_defaults(func=cmd_train_flow)

    p = sub.add_parser(
        "generate", help="generate meshes: structure flow -> latent flow -> VAE decoder -> mesh files",
        description="Sample N meshes conditioned on a vertex count and write DIR/generated-XX.obj|glb plus "
                    "DIR/generated.jsonl (one JSON object per mesh: mesh, vertices, faces, components, watertight, "
                    "seconds, target_vertices, ...).")
    p.add_argument("--vae", required=True, metavar="RUN")
    p.add_argument("--structure", required=True, metavar="RUN2", help="structure flow run")
    p.add_argument("--latent", required=True, metavar="RUN3", help="latent flow run")
    p.add_argument("--n", type=positive_int, default=4, help="meshes to generate (default 4)")
    p.add_argument("--vertices", type=positive_int, default=None,
                   help="requested vertex count (default: unconditional)")
    p.add_argument("--seed", type=seed, default=0,
                   help="seed of the first mesh; mesh i uses seed + i (default 0)")
    p.add_argument("--format", choices=("obj", "glb"), default="obj", help="mesh file format (default obj)")
    p.add_argument("--out", required=True, metavar="DIR")
    _sampler_options(p)
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser(
        "remesh", help="geometry-conditioned generation: a new mesh with about N vertices on an input's shape",
        description="Voxelise INPUT (any format `lato normalize` reads) at the VAE's base resolution, generate "
                    "T-voxel latents there with the latent flow conditioned on --vertices, decode with the VAE and "
                    "write OUT in the input's units. Prints the Chamfer distance to the input.")
    p.add_argument("input", metavar="INPUT")
    p.add_argument("--vae", required=True, metavar="RUN")
    p.add_argument("--latent", required=True, metavar="RUN3", help="latent flow run")
    p.add_argument("--vertices", type=positive_int, required=True, help="requested vertex count")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--out", required=True, metavar="OUT", help="output mesh file (.obj or .glb)")
    p.add_argument("--max-bytes", type=positive_int, default=512 << 20,
                   help="refuse larger input files (default 512 MiB)")
    p.add_argument("--metric-points", type=positive_int, default=100_000,
                   help="surface points per side for the Chamfer distance to the input (default 100k, as the oracle)")
    _sampler_options(p)
    p.set_defaults(func=cmd_remesh)
