"""The pieces of the training loop (:class:`lato_model.train.trainer.Trainer` puts them together).

- Run folders: :func:`check_run_dir` (refuses to start over a trained run or to write into another
  command's output), :func:`write_json` (atomic).
- Checkpoints: :func:`save_checkpoint` / :func:`load_checkpoint` (atomic write; read back with
  ``torch.load(weights_only=True)``; a corrupt or foreign file raises :class:`CheckpointError`).
  A checkpoint holds model, optimizer, scheduler, RNG states, the loader's ``state_dict`` and the step.
- Optimisation: :func:`make_optimizer` (AdamW, no decay on biases / norms), :func:`cosine_schedule`,
  :func:`ema_update`.
- Logging: :class:`MetricLogger` (CSV, plus TensorBoard when installed), :func:`progress` (tqdm bar
  showing the loss terms).
- Precision and compilation: :func:`autocast` (``fp32``, or ``bf16`` autocast over fp32 weights),
  :func:`compile_module` (``torch.compile``, checked first by :func:`check_compile`).
- Distributed: :func:`init_distributed`, :class:`DistInfo`, :func:`all_reduce_mean`, :func:`barrier`.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import random
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist

CHECKPOINT_FORMAT = "lato-checkpoint-v1"
PRECISIONS = ("fp32", "bf16")


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used (missing, truncated, corrupt, or not ours): a ValueError, so
    a command exits 2 naming the file."""


class CompileError(ValueError):
    """``torch.compile`` cannot run here (no working C++ compiler on CPU, no Triton on CUDA, an unknown
    backend): a ValueError, so a command exits 2 saying what to install or to leave ``--compile`` out."""


# ----------------------------------------------------------------------------- run folders


def check_run_dir(out_dir: str, checkpoint: str, resume: bool, what: str) -> None:
    """Refuse ``out_dir`` when it holds another command's output (a dataset of ``lato shards``, a LOD
    set, ...) or, without ``resume``, when it already holds ``checkpoint`` (a trained ``what``), which
    a new run would overwrite: the output-folder rules of every command (``pipeline.format.outputs``)."""
    from pipeline.format.outputs import TRAINING_RUN, check_output_folder

    check_output_folder(out_dir, TRAINING_RUN, f"training a {what}", resume=resume, trained=checkpoint, what=what)


def write_json(path: str, obj: dict) -> None:
    """Write ``obj`` to ``path`` atomically (temp file + rename), keys sorted."""
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, "w") as fh:
            json.dump(obj, fh, indent=1, sort_keys=True)
            fh.write("\n")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


# ----------------------------------------------------------------------------- RNG


def rng_state() -> dict:
    """Python, numpy and torch (CPU + CUDA when present) RNG states, as weights_only-safe values."""
    np_state = np.random.get_state()
    state = {"python": _to_safe(random.getstate()),
             "numpy": {"key": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                       "has_gauss": int(np_state[3]), "gauss": float(np_state[4])},
             "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    """Restore what :func:`rng_state` returned."""
    random.setstate(_from_safe(state["python"]))
    n = state["numpy"]
    np.random.set_state(("MT19937", n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _to_safe(x):
    return [_to_safe(v) for v in x] if isinstance(x, tuple) else x


def _from_safe(x):
    return tuple(_from_safe(v) for v in x) if isinstance(x, list) else x


# ----------------------------------------------------------------------------- sizes

TRAINING_COPIES = 4  # weights, gradients and AdamW's two moments, float32 each


def available_memory(device: str = "cpu") -> int:
    """Bytes of memory free for a model on ``device`` (a CUDA device's free memory, else the host's
    available memory)."""
    if str(device).startswith("cuda") and torch.cuda.is_available():
        return int(torch.cuda.mem_get_info(torch.device(device))[0])
    import psutil

    return int(psutil.virtual_memory().available)


def check_model_fits(build, what: str, device: str = "cpu", training: bool = True) -> int:
    """The parameter count of the model ``build()`` makes, built on the meta device (nothing
    allocated); ValueError when its parameters (for ``training``, with their gradients and AdamW's
    moments) need more memory than ``device`` has free: an absurd size in a config or a checkpoint's
    config is refused before any allocation, naming it."""
    with torch.device("meta"):
        model = build()
    n = sum(p.numel() for p in model.parameters())
    need = n * 4 * (TRAINING_COPIES if training else 1)
    free = available_memory(device)
    if need > free:
        raise ValueError(f"the {what} has {n:,} parameters: {need / 2 ** 30:,.1f} GiB"
                         f"{' with gradients and optimiser state' if training else ''}, more than the "
                         f"{free / 2 ** 30:,.1f} GiB free on {device}; check the config's sizes (width, depth, "
                         f"channels, resolution)")
    return n


# ----------------------------------------------------------------------------- checkpoints


def save_checkpoint(path: str, *, model: torch.nn.Module, optimizer=None, scheduler=None, step: int = 0,
                    loader_state: dict | None = None, config: dict | None = None, extra: dict | None = None) -> str:
    """Write a checkpoint atomically (temp file + rename) and return ``path``.

    ``model`` may be DDP-wrapped (its ``.module`` is saved). ``config`` and ``extra`` must hold only
    plain values (str, int, float, bool, None, lists/dicts of them, tensors)."""
    net = model.module if hasattr(model, "module") else model
    payload = {"format": CHECKPOINT_FORMAT, "step": int(step), "model": net.state_dict(),
               "optimizer": optimizer.state_dict() if optimizer is not None else None,
               "scheduler": scheduler.state_dict() if scheduler is not None else None,
               "rng": rng_state(), "loader": loader_state, "config": config, "extra": extra or {}}
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as err:  # torch reports a short write as RuntimeError ("unexpected pos")
        raise _write_error(err, tmp, path) from err
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def _write_error(err: Exception, tmp: str, path: str) -> Exception:
    """The OSError of a failed write of ``path``: the error itself, or for torch's RuntimeError of a
    short write the errno the filesystem would give (ENOSPC when it has no space left)."""
    import errno
    import shutil

    if isinstance(err, OSError):
        return err
    try:
        full = shutil.disk_usage(os.path.dirname(os.path.abspath(path))).free < (1 << 20)
    except OSError:
        full = False
    if full or "unexpected pos" in str(err) or "write" in str(err).lower():
        code = errno.ENOSPC if full else errno.EIO
        return OSError(code, os.strerror(code), path)
    return err


def load_checkpoint(path: str, map_location="cpu") -> dict:
    """Read a checkpoint with ``torch.load(weights_only=True)``; raise CheckpointError naming the file
    and what to do when it is missing, unreadable, or not a lato checkpoint."""
    if not os.path.isfile(path):
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises RuntimeError / UnpicklingError / EOFError / zipfile errors
        raise CheckpointError(f"checkpoint {path} is corrupt or truncated ({type(err).__name__}: "
                              f"{str(err).splitlines()[0] if str(err) else ''}); delete it and resume from an "
                              f"earlier checkpoint, or retrain") from err
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a {CHECKPOINT_FORMAT} file")
    return payload


def restore(payload: dict, *, model: torch.nn.Module, optimizer=None, scheduler=None, rng: bool = True) -> int:
    """Load a checkpoint's states into the given objects; returns its step."""
    net = model.module if hasattr(model, "module") else model
    net.load_state_dict(payload["model"])
    if optimizer is not None and payload.get("optimizer") is not None:
        optimizer.load_state_dict(payload["optimizer"])
    if scheduler is not None and payload.get("scheduler") is not None:
        scheduler.load_state_dict(payload["scheduler"])
    if rng and payload.get("rng") is not None:
        set_rng_state(payload["rng"])
    return int(payload["step"])


# ----------------------------------------------------------------------------- optimisation


def make_optimizer(model: torch.nn.Module, lr: float, weight_decay: float = 0.0,
                   betas: tuple[float, float] = (0.9, 0.999)) -> torch.optim.AdamW:
    """AdamW; weight decay on matrices only (not biases, norms, embeddings' 1-D params)."""
    decay = [p for p in model.parameters() if p.requires_grad and p.ndim >= 2]
    no_decay = [p for p in model.parameters() if p.requires_grad and p.ndim < 2]
    groups = [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=lr, betas=betas)


def cosine_schedule(optimizer, total_steps: int, final_lr_ratio: float = 0.1,
                    warmup_steps: int = 0) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up, then cosine decay from the base lr to ``final_lr_ratio * lr`` at ``total_steps``."""
    total = max(int(total_steps), 1)

    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        t = min(max(step - warmup_steps, 0) / max(total - warmup_steps, 1), 1.0)
        return final_lr_ratio + (1 - final_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t))
    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


@torch.no_grad()
def ema_update(ema: torch.nn.Module, model: torch.nn.Module, decay: float) -> None:
    """ema <- decay * ema + (1 - decay) * model, parameter by parameter."""
    for e, p in zip(ema.parameters(), model.parameters()):
        e.lerp_(p.detach(), 1.0 - decay)


# ----------------------------------------------------------------------------- precision and compilation


def device_type(device) -> str:
    """``cuda`` or ``cpu`` (what ``torch.autocast`` takes) of a device such as ``cuda:1``."""
    return torch.device(device).type


def check_precision(precision: str, device) -> None:
    """ValueError unless ``precision`` is one of :data:`PRECISIONS` and runs on ``device``."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "bf16" and device_type(device) == "cuda" and not torch.cuda.is_bf16_supported():
        raise ValueError(f"--precision bf16: {torch.cuda.get_device_name(torch.device(device))} has no bfloat16; "
                         f"train with --precision fp32")


def autocast(precision: str, device):
    """The context the loss is computed in: nothing for ``fp32``; for ``bf16``, ``torch.autocast`` to
    bfloat16 on ``device``'s type (matrix products, convolutions and attention in bf16; the weights,
    their gradients and the optimiser stay float32, so no loss scaling is needed). The losses cast
    their inputs to float32 themselves, which CPU autocast does not do."""
    check_precision(precision, device)
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=device_type(device), dtype=torch.bfloat16)


def check_compile(device, backend: str = "inductor") -> None:
    """Compile and run a one-line function on ``device`` with ``backend``; CompileError naming the cause
    and what to do when torch.compile cannot start (a few seconds the first time, cached after)."""
    def probe(x):
        return x * 2.0 + 1.0

    try:
        out = torch.compile(probe, backend=backend, fullgraph=True)(torch.ones(4, device=device))
        torch.testing.assert_close(out, torch.full((4,), 3.0, device=device))
    except Exception as err:
        what = ("a Triton build matching torch (pip install triton)" if device_type(device) == "cuda" else
                "a working C++ compiler and the Python headers (apt-get install g++ python3-dev, or point CXX "
                "at one)")
        first = next((line for line in str(err).splitlines() if line.strip()), type(err).__name__)
        raise CompileError(f"--compile: torch.compile ({backend}) cannot run on {device} ({first}); it needs "
                           f"{what}; or train without --compile") from err


def compile_module(module: torch.nn.Module, backend: str = "inductor") -> torch.nn.Module:
    """``torch.compile(module)`` with dynamic shapes (the number of active voxels, hence of rows,
    differs from batch to batch; the sparse ops' data-dependent steps break the graph there and run
    eagerly). Compilation happens at the first call: run :func:`check_compile` before. The compiled
    module shares ``module``'s parameters; save and load ``module`` itself (its ``state_dict`` keys
    carry no ``_orig_mod.`` prefix)."""
    return torch.compile(module, backend=backend, dynamic=True)


# ----------------------------------------------------------------------------- logging


class MetricLogger:
    """Append rows of scalars to ``DIR/log.csv`` (header from the first row written; columns that
    appear later are added by rewriting the file) and to TensorBoard under ``DIR/tb`` when installed.
    Only the main process should write (pass ``enabled=False`` elsewhere)."""

    def __init__(self, out_dir: str, enabled: bool = True, tensorboard: bool = True):
        self.path = os.path.join(out_dir, "log.csv")
        self.enabled = enabled
        self.tb = None
        if enabled and tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self.tb = SummaryWriter(os.path.join(out_dir, "tb"))
            except ImportError:  # tensorboard is an optional dependency: CSV only
                self.tb = None

    def log(self, step: int, values: dict) -> None:
        if not self.enabled:
            return
        row = {"step": int(step), **{k: float(v) for k, v in values.items()}}
        fields = self._fields()
        if fields is None or set(row) - set(fields):
            fields = list(dict.fromkeys((fields or []) + list(row)))
            old = self.read() if os.path.exists(self.path) else []
            with open(self.path, "w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=fields)
                w.writeheader()
                w.writerows(old)
        with open(self.path, "a", newline="") as fh:
            csv.DictWriter(fh, fieldnames=fields).writerow(row)
        if self.tb is not None:
            for k, v in values.items():
                self.tb.add_scalar(k, float(v), step)

    def truncate(self, step: int) -> None:
        """Drop the rows after ``step`` (a run resuming from its checkpoint at ``step`` writes them again)."""
        if not self.enabled or not os.path.exists(self.path):
            return
        fields = self._fields()
        if fields is None:
            return
        keep = [r for r in self.read() if int(float(r["step"])) <= step]
        with open(self.path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=fields)
            w.writeheader()
            w.writerows(keep)

    def _fields(self):
        if not os.path.exists(self.path):
            return None
        with open(self.path, newline="") as fh:
            return next(csv.reader(fh), None)

    def read(self) -> list[dict]:
        """Every row written so far (values as strings)."""
        with open(self.path, newline="") as fh:
            return list(csv.DictReader(fh))

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def progress(total: int, initial: int = 0, enabled: bool = True, desc: str = "train"):
    """A tqdm bar; call ``bar.set_postfix(loss=..., prune=...)`` to show the loss terms."""
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, disable=not enabled, desc=desc, dynamic_ncols=True,
                mininterval=1.0)


def format_terms(terms: dict) -> dict:
    """Short strings of loss terms for a progress bar."""
    return {k: f"{float(v):.4g}" for k, v in terms.items()}


# ----------------------------------------------------------------------------- distributed


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands: rank, world size, local rank, the device it trains on."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: str = "cpu"

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def init_distributed(backend: str | None = None, device: str | None = None) -> DistInfo:
    """Join the process group described by torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK,
    MASTER_ADDR, MASTER_PORT); a single process when WORLD_SIZE is unset or 1.

    backend defaults to nccl when CUDA is available, else gloo; device defaults to ``cuda:LOCAL_RANK``
    with CUDA, else cpu."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    cuda = torch.cuda.is_available() and (device is None or device.startswith("cuda"))
    if device is None:
        device = f"cuda:{local}" if cuda else "cpu"
    if cuda:
        torch.cuda.set_device(torch.device(device))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend or ("nccl" if cuda else "gloo"), rank=rank, world_size=world)
    return DistInfo(rank, world, local, device)


def all_reduce_mean(t: torch.Tensor) -> torch.Tensor:
    """Mean of ``t`` over all ranks (``t`` itself when not distributed)."""
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        t = t.clone()
        dist.all_reduce(t)
        t /= dist.get_world_size()
    return t


def barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()

