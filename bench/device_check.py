"""One command for a GPU machine: the whole training path on the device, in one table.

    .venv/bin/python bench/device_check.py                  # every case (a few minutes on one H100)
    .venv/bin/python bench/device_check.py --steps 20 --configs compact

It builds the data (``lato shards`` of the bundled corpus, as ``make shards``; ``--data`` reuses a
dataset), then runs ``--steps`` optimiser steps (default 50) of each case: the VAE in the compact
and the paper config, then ``lato encode`` of the data with the compact VAE (one process per
device), then the structure and the latent flow in the same configs; each in fp32 and bf16, on one
device and, with two or more devices, DDP over all of them (``torchrun --standalone``). Each case runs
in its own process and prints one row: seconds per step (the mean over the steps after the first
five), items per second (assets per step over all ranks / seconds per step), peak GPU memory of rank
0 (``torch.cuda.max_memory_allocated``), and the loss at step 1 and at the last step.

It is not part of CI. On a machine without CUDA it says so and exits 0 (``--allow-cpu`` runs the same
cases on the CPU, for checking the script itself with ``--configs tiny --steps 3``).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

LATO = [sys.executable, "-m", "pipeline.cli"]


def _log_rows(run: str) -> list[dict]:
    with open(os.path.join(run, "log.csv"), newline="") as fh:
        return list(csv.DictReader(fh))


def run_case(case: dict) -> None:
    """One training case in this process (under torchrun: one rank); rank 0 writes ``case["result"]``."""
    import torch

    from lato_model.configs import load_config
    from lato_model.train.common import init_distributed

    info = init_distributed(device=None if case["device"] == "cuda" else "cpu")
    if info.device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    steps, kind = case["steps"], case["kind"]
    over = dict(steps=steps, log_every=1, checkpoint_every=10 ** 9)
    t0 = time.perf_counter()
    if kind == "vae":
        from lato_model.train.trainer import Trainer
        from lato_model.train.vae import VAETask

        cfg = load_config(case["config"], "vae", **over)
        task = VAETask(cfg, case["data"])
        Trainer(task, case["out"], info=info, show_progress=False, precision=case["precision"],
                compile=case["compile"]).fit()
        batch = cfg.optimisation.batch_size
    else:
        from lato_model.train.flow import train_flow_from_args

        cfg = load_config(case["config"], kind, **over)
        path = os.path.join(case["out"] + ".json")
        with open(path, "w") as fh:
            json.dump(cfg.to_dict(), fh)
        if kind == "structure":
            train_flow_from_args(kind, case["out"], manifest=case["data"], vae=case["vae"], config=path,
                                 show_progress=False, dist_info=info, precision=case["precision"],
                                 compile=case["compile"])
        else:
            train_flow_from_args(kind, case["out"], latents=case["latents"], config=path, show_progress=False,
                                 dist_info=info, precision=case["precision"], compile=case["compile"])
        batch = cfg.optimisation.batch_size
    wall = time.perf_counter() - t0
    if not info.is_main:
        return
    rows = _log_rows(case["out"])
    per_step = [float(r["sec_per_step"]) for r in rows[5:]] or [float(r["sec_per_step"]) for r in rows]
    sec = sum(per_step) / len(per_step)
    peak = torch.cuda.max_memory_allocated() / 2 ** 30 if info.device.startswith("cuda") else float("nan")
    result = {"s_per_step": sec, "items_per_s": batch * info.world_size / sec, "peak_gib": peak,
              "loss_first": float(rows[0]["loss"]), "loss_last": float(rows[-1]["loss"]), "wall_s": wall,
              "steps": len(rows)}
    with open(case["result"], "w") as fh:
        json.dump(result, fh)


def _spawn(case: dict, world: int, env: dict) -> dict:
    arg = ["--case", json.dumps(case)]
    script = os.path.abspath(__file__)
    if world > 1:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={world}", script, *arg]
    else:
        cmd = [sys.executable, script, *arg]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    if res.returncode != 0 or not os.path.exists(case["result"]):
        tail = (res.stderr or res.stdout).strip().splitlines()[-3:]
        return {"error": " | ".join(tail)[:300] or f"exit {res.returncode}", "wall_s": time.perf_counter() - t0}
    with open(case["result"]) as fh:
        return json.load(fh)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=50, help="optimiser steps per case (default 50)")
    p.add_argument("--configs", default="compact,paper", help="configs to run (default compact,paper)")
    p.add_argument("--precisions", default="fp32,bf16")
    p.add_argument("--data", default=None, help="a `lato shards` dataset to use (default: build the bundled corpus)")
    p.add_argument("--work", default=None, help="folder for the runs (default: a temporary one, removed)")
    p.add_argument("--compile", action="store_true", help="every case through torch.compile (the first steps compile)")
    p.add_argument("--ddp", type=int, default=None,
                   help="processes of the DDP cases (default: every CUDA device; with --allow-cpu, gloo on the CPU)")
    p.add_argument("--allow-cpu", action="store_true", help="run on the CPU when there is no CUDA device")
    p.add_argument("--case", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.case:
        run_case(json.loads(args.case))
        return 0
    import torch

    cuda = torch.cuda.is_available()
    if not cuda and not args.allow_cpu:
        print("device_check: no CUDA device here (torch.cuda.is_available() is False); nothing to check. Run it on "
              "a GPU machine (docs/model.md, 'The device check'), or pass --allow-cpu to try the script on the CPU.")
        return 0
    n_dev = torch.cuda.device_count() if cuda else 1
    ddp = args.ddp if args.ddp is not None else n_dev
    name = torch.cuda.get_device_name(0) if cuda else "cpu"
    work = args.work or tempfile.mkdtemp(prefix="lato-device-check-")
    os.makedirs(work, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    try:
        data = args.data
        if data is None:
            data = os.path.join(work, "data")
            subprocess.run([*LATO, "shards", "manifests/sample_corpus.jsonl", "--out", data, "--max-failed", "3",
                            "--quiet"], cwd=ROOT, env=env, check=True, stdout=subprocess.DEVNULL)
        print(f"device check: {n_dev} x {name}, torch {torch.__version__}, {args.steps} steps per case"
              f"{', compiled' if args.compile else ''}; data {data} ({time.perf_counter() - t0:.0f} s)")
        worlds = [1] + ([ddp] if ddp > 1 else [])
        configs = [c for c in args.configs.split(",") if c]
        precisions = [x for x in args.precisions.split(",") if x]
        device = "cuda" if cuda else "cpu"
        rows = []

        def case(kind, config, precision, world, **extra):
            tag = f"{kind}-{config}-{precision}-x{world}"
            c = {"kind": kind, "config": config, "precision": precision, "steps": args.steps, "device": device,
                 "compile": args.compile,
                 "data": data, "out": os.path.join(work, tag), "result": os.path.join(work, tag + ".result.json"),
                 **extra}
            r = _spawn(c, world, env)
            rows.append((kind, config, precision, world, r))
            _print_row(rows[-1])
            return c["out"]

        print("| model | config | precision | devices | s/step | items/s | peak GiB | loss step 1 | loss last |")
        print("|---|---|---|---|---|---|---|---|---|")
        vae_runs = {}
        for config in configs:
            for precision in precisions:
                for world in worlds:
                    out = case("vae", config, precision, world)
                    vae_runs.setdefault(config, out)
        for config in configs:
            vae = vae_runs[config]
            latents = os.path.join(work, f"latents-{config}")
            devices = ",".join(f"cuda:{i}" for i in range(n_dev)) if cuda else None
            enc = [*LATO, "encode", "--vae", vae, "--data", data, "--out", latents, "--quiet"]
            te = time.perf_counter()
            res = subprocess.run(enc + (["--devices", devices] if devices else []), cwd=ROOT, env=env,
                                 capture_output=True, text=True)
            print(f"encode {config}: {'ok' if res.returncode == 0 else 'FAILED ' + res.stderr.strip()[-200:]} "
                  f"({time.perf_counter() - te:.1f} s)")
            for kind in ("structure", "latent"):
                for precision in precisions:
                    for world in worlds:
                        case(kind, config, precision, world, vae=vae, latents=latents)
        bad = [r for r in rows if "error" in r[4]]
        print(f"{len(rows) - len(bad)} of {len(rows)} cases ran; {time.perf_counter() - t0:.0f} s in all")
        return 1 if bad else 0
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


def _print_row(row) -> None:
    kind, config, precision, world, r = row
    if "error" in r:
        print(f"| {kind} | {config} | {precision} | {world} | FAILED: {r['error']} |||||", flush=True)
        return
    print(f"| {kind} | {config} | {precision} | {world} | {r['s_per_step']:.3f} | {r['items_per_s']:.1f} | "
          f"{r['peak_gib']:.2f} | {r['loss_first']:.4f} | {r['loss_last']:.4f} |", flush=True)


if __name__ == "__main__":
    sys.exit(main())
