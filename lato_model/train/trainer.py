"""One training loop for every model: a :class:`Task` says how its model is built, where its batches
come from and how a batch becomes a loss; :class:`Trainer` owns the rest.

Each step: ``optimisation.accumulate`` micro-batches, each the task's batch -> its loss terms ->
backward of loss / accumulate (summing the gradients) -> gradient clipping -> AdamW step on a linear
warm-up + cosine schedule -> EMA update (``optimisation.ema_decay`` > 0). Across processes
(``torchrun``; gloo on CPU, nccl on GPUs) the model is wrapped in DistributedDataParallel (gradients
are all-reduced on the last micro-batch only, ``no_sync`` before) and the logged terms, each the mean
over the step's micro-batches, are averaged over ranks. The main process writes the run folder: the
task's JSON files (``config.json``), ``log.csv`` (one row per ``log_every`` steps and at the last
step, plus TensorBoard under ``tb/`` when it is installed) and the checkpoint (model, EMA weights,
optimiser, schedule, RNG, the batch source's state, step, and under ``extra["trainer"]`` the
precision and compilation of the call that wrote it; every ``checkpoint_every`` steps and when the
call ends). ``resume`` continues from the checkpoint exactly: the same weights, optimiser state and
data position as a run that was never stopped, and the log rows after the checkpoint are written again.

Runtime options of a :class:`Trainer` (not part of the config; a resume may change them):
``precision`` ``fp32`` or ``bf16`` (the loss computed under bfloat16 autocast, the weights and the
optimiser float32: ``common.autocast``) and ``compile`` (the model's forward through
``torch.compile``, dynamic shapes; checkpoints and the EMA hold the plain module).

Batch sources give ``batch(step, micro=0)``, micro-batch ``micro`` of step ``step``, and a
``state_dict``. :class:`LoaderBatches` streams a ``pipeline.loader`` loader epoch after epoch (each
call the next batch; its ``state_dict`` goes into the checkpoint); :class:`StepBatches` draws the
assets of micro-batch k of step s (and the generator the loss then draws its noise from) from a
generator seeded by (seed, s, rank, k), so it needs no state to resume.
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import time
from dataclasses import dataclass

import torch

from lato_model.configs import OptimisationConfig, TrainConfig
from lato_model.train.common import (
    DistInfo,
    MetricLogger,
    all_reduce_mean,
    autocast,
    barrier,
    check_compile,
    check_model_fits,
    check_precision,
    check_run_dir,
    compile_module,
    cosine_schedule,
    ema_update,
    format_terms,
    load_checkpoint,
    make_optimizer,
    progress,
    restore,
    save_checkpoint,
    write_json,
)

__all__ = ["Task", "Trainer", "TrainResult", "LoaderBatches", "StepBatches", "CHECKPOINT_FILE", "LOG_FILE"]

CHECKPOINT_FILE = "checkpoint.pt"
LOG_FILE = "log.csv"


# ----------------------------------------------------------------------------- batch sources


class LoaderBatches:
    """The batches of a ``MeshDataLoader``, epoch after epoch. An epoch that gives this rank nothing
    (its share of the dropped tail was all of it) moves on to the next; two in a row are an error."""

    def __init__(self, loader, where: str, rank: int = 0, world_size: int = 1):
        self.loader = loader
        self.where = where
        self.rank, self.world_size = rank, world_size
        self._stream = None

    def batch(self, step: int, micro: int = 0):
        """The loader's next batch (``step`` and ``micro`` are not needed: the loader's position is its state)."""
        if self._stream is None:
            self._stream = self._epochs()
        return next(self._stream)

    def _epochs(self):
        empty = 0
        while True:
            yielded = 0
            for batch in self.loader:
                yielded += 1
                yield batch
            if yielded:
                empty = 0
                continue
            if empty:
                raise ValueError(f"{self.where}: no batch for rank {self.rank} in two epochs (fewer assets than "
                                 f"world size x batch size = {self.world_size} x {self.loader.batch_size}?)")
            empty += 1
            self.loader.dataset.set_epoch(self.loader.dataset.epoch + 1)

    def state_dict(self) -> dict:
        return self.loader.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.loader.load_state_dict(state)


def step_generator(seed: int, step: int, rank: int = 0, micro: int = 0) -> torch.Generator:
    """The generator of micro-batch ``micro`` of step ``step`` on rank ``rank``. Micro-batch 0 is the
    step's own generator; micro-batch k > 0 is seeded by the k-th 62-bit draw of it."""
    gen = torch.Generator().manual_seed((seed * 1_000_003 + step) * 1009 + rank)
    if micro:
        gen = torch.Generator().manual_seed(int(torch.randint(1 << 62, (micro,), generator=gen)[-1]))
    return gen


def pick(n_items: int, batch_size: int, gen: torch.Generator) -> list[int]:
    """``batch_size`` indices in [0, n_items): distinct when batch_size <= n_items, else whole
    permutations and then a part of one."""
    reps = -(-batch_size // n_items)
    return torch.cat([torch.randperm(n_items, generator=gen) for _ in range(reps)])[:batch_size].tolist()


class StepBatches:
    """Micro-batch k of step ``s`` over ``n_items`` in-memory items: ``(indices, generator)``, the
    generator :func:`step_generator` (seed, s, rank, k) already past the draw of the indices (the loss
    draws its noise from it)."""

    def __init__(self, n_items: int, batch_size: int, seed: int, rank: int = 0):
        if n_items < 1:
            raise ValueError("no training items")
        self.n_items, self.batch_size, self.seed, self.rank = n_items, batch_size, seed, rank

    def batch(self, step: int, micro: int = 0) -> tuple[list[int], torch.Generator]:
        gen = step_generator(self.seed, step, self.rank, micro)
        return pick(self.n_items, self.batch_size, gen), gen

    def state_dict(self) -> None:
        return None

    def load_state_dict(self, state) -> None:
        pass


# ----------------------------------------------------------------------------- tasks


class Task:
    """What one model's training adds to the loop. A subclass sets ``what`` and ``config`` and
    implements :meth:`build_model`, :meth:`batches` and :meth:`loss`."""

    what = "model"                    # names the model in messages and on the progress bar
    config: TrainConfig
    checkpoint_file = CHECKPOINT_FILE
    logs = True                       # write log.csv

    @property
    def optimisation(self) -> OptimisationConfig:
        return self.config.optimisation

    @property
    def init_seed(self) -> int:
        """The torch seed the model's initial weights are drawn with."""
        return self.optimisation.seed

    def build_model(self) -> torch.nn.Module:
        raise NotImplementedError

    def batches(self, info: DistInfo):
        """This rank's batch source (:class:`LoaderBatches`, :class:`StepBatches`)."""
        raise NotImplementedError

    def loss(self, net, batch, step: int, device: str) -> dict:
        """The loss terms of one (micro-)batch: ``loss`` (minimised) and any others to show and log,
        each a scalar tensor. ``net`` is the model, DDP-wrapped across processes, compiled with
        ``compile``; with ``precision`` bf16 this runs under autocast, so the loss itself should be
        computed in float32 (cast the model's outputs)."""
        raise NotImplementedError

    def run_files(self) -> dict:
        """JSON documents the main process writes into the run folder when training starts."""
        return {}

    def checkpoint_config(self) -> dict:
        """The config stored in the checkpoint."""
        return self.config.to_dict()


# ----------------------------------------------------------------------------- the loop


@dataclass
class TrainResult:
    """What a :meth:`Trainer.fit` call did: the trained model (and its EMA), the schedule's length,
    the steps this call ran, the last step's loss (mean over ranks) and the seconds per step."""

    what: str
    model: torch.nn.Module
    ema: torch.nn.Module | None
    steps: int
    steps_run: int
    final_loss: float
    sec_per_step: float
    out_dir: str


class Trainer:
    """Trains ``task`` into the run folder ``out_dir`` (see the module). ``precision``: ``fp32`` or
    ``bf16`` (autocast of the loss, float32 weights); ``compile``: run the model through
    ``torch.compile`` (True: the inductor backend; a string names another backend)."""

    def __init__(self, task: Task, out_dir: str, *, info: DistInfo = DistInfo(), show_progress: bool = True,
                 tensorboard: bool = True, precision: str = "fp32", compile: bool | str = False):
        check_precision(precision, info.device)
        self.task, self.out_dir, self.info = task, out_dir, info
        self.show_progress, self.tensorboard = show_progress, tensorboard
        self.precision = precision
        self.backend = ("inductor" if compile is True else compile) or None

    @property
    def runtime(self) -> dict:
        """How this trainer runs (recorded in each checkpoint's ``extra["trainer"]``)."""
        return {"precision": self.precision, "compile": self.backend, "world_size": self.info.world_size}

    @property
    def checkpoint_path(self) -> str:
        return os.path.join(self.out_dir, self.task.checkpoint_file)

    def check(self, resume: bool) -> None:
        """Refuse a dataset folder, and a trained run unless ``resume`` (see ``check_run_dir``)."""
        check_run_dir(self.out_dir, self.task.checkpoint_file, resume, self.task.what)

    def fit(self, *, resume: bool = False, stop_after: int | None = None, init_from: str | None = None) -> TrainResult:
        """Train up to ``optimisation.steps`` (``resume``: from the checkpoint in the run folder).
        ``stop_after`` ends this call after that many steps, checkpointed, as an interruption would.
        ``init_from`` (a run folder of the same task; not when resuming) starts from its weights with a
        new optimiser, schedule and data order."""
        task, opt, info = self.task, self.task.optimisation, self.info
        self.check(resume)
        if self.backend:
            check_compile(info.device, self.backend)
        torch.manual_seed(task.init_seed)  # the same initial weights on every rank (DDP broadcasts them too)
        check_model_fits(task.build_model, f"{task.what} {task.config.name!r}", info.device)
        model = task.build_model().to(info.device)
        source = task.batches(info)
        resuming = resume and os.path.exists(self.checkpoint_path)
        if init_from and not resuming:
            self._load_weights(model, init_from)
        ema = copy.deepcopy(model).requires_grad_(False) if opt.ema_decay > 0 else None
        optimizer = make_optimizer(model, opt.lr, opt.weight_decay)
        schedule = cosine_schedule(optimizer, opt.steps, opt.final_lr_ratio, opt.warmup_steps)
        os.makedirs(self.out_dir, exist_ok=True)
        logger = MetricLogger(self.out_dir, enabled=info.is_main and task.logs, tensorboard=self.tensorboard)
        step = 0
        if resuming:
            payload = load_checkpoint(self.checkpoint_path, map_location=info.device)
            step = restore(payload, model=model, optimizer=optimizer, scheduler=schedule)
            if payload.get("loader") is not None:
                source.load_state_dict(payload["loader"])
            if ema is not None:
                ema.load_state_dict(payload["extra"]["ema"])
            logger.truncate(step)
        if info.is_main:
            for name, doc in task.run_files().items():
                write_json(os.path.join(self.out_dir, name), doc)
        ddp = net = model
        if info.distributed:
            ddp = net = torch.nn.parallel.DistributedDataParallel(
                model, device_ids=[info.device] if info.device.startswith("cuda") else None)
        if self.backend:
            net = compile_module(net, self.backend)

        end = opt.steps if stop_after is None else min(opt.steps, step + stop_after)
        bar = progress(opt.steps, step, enabled=self.show_progress and info.is_main,
                       desc=f"{task.what} {task.config.name}")
        max_norm = opt.grad_clip if opt.grad_clip > 0 else math.inf
        start, logged, last_loss = step, step, math.nan
        t_start = t_window = time.perf_counter()
        model.train()
        while step < end:
            optimizer.zero_grad(set_to_none=True)
            terms = self._accumulate(net, ddp, source, step, opt.accumulate)
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm)
            optimizer.step()
            schedule.step()
            if ema is not None:
                ema_update(ema, model, opt.ema_decay)
            step += 1
            shown = {k: float(all_reduce_mean(v.detach()) if info.distributed else v.detach())
                     for k, v in terms.items()}
            last_loss = shown["loss"]
            bar.update(1)
            bar.set_postfix(format_terms(shown))
            if step % opt.log_every == 0 or step == opt.steps:
                now = time.perf_counter()
                logger.log(step, {**shown, "lr": schedule.get_last_lr()[0], "grad_norm": float(grad_norm),
                                  "sec_per_step": (now - t_window) / (step - logged)})
                t_window, logged = now, step
            if step % opt.checkpoint_every == 0 or step in (opt.steps, end):
                if info.is_main:
                    extra = {"trainer": self.runtime, **({"ema": ema.state_dict()} if ema is not None else {})}
                    save_checkpoint(self.checkpoint_path, model=model, optimizer=optimizer, scheduler=schedule,
                                    step=step, loader_state=source.state_dict(), config=task.checkpoint_config(),
                                    extra=extra)
                if info.distributed:
                    barrier()
        bar.close()
        logger.close()
        return TrainResult(task.what, model, ema, opt.steps, step - start, last_loss,
                           (time.perf_counter() - t_start) / max(step - start, 1), self.out_dir)

    def _accumulate(self, net, ddp, source, step: int, accumulate: int) -> dict:
        """Forward and backward ``accumulate`` micro-batches of ``step``, each loss scaled by 1 / accumulate
        (DDP all-reduces on the last one only); returns each term's mean over them, detached."""
        total: dict = {}
        for micro in range(accumulate):
            batch = source.batch(step, micro=micro) if micro else source.batch(step)
            hold = self.info.distributed and micro < accumulate - 1  # all-reduce with the last micro-batch
            with ddp.no_sync() if hold else contextlib.nullcontext():
                with autocast(self.precision, self.info.device):
                    terms = self.task.loss(net, batch, step, self.info.device)
                (terms["loss"].float() / accumulate).backward()
            for k, v in terms.items():
                total[k] = total.get(k, 0.0) + v.detach().float() / accumulate
        return total

    def _load_weights(self, model: torch.nn.Module, run_dir: str) -> None:
        """The weights of the run ``run_dir`` into ``model``; ValueError naming both configs when the
        architectures differ."""
        payload = load_checkpoint(os.path.join(run_dir, self.task.checkpoint_file), self.info.device)
        try:
            model.load_state_dict(payload["model"])
        except RuntimeError as err:
            theirs = (payload.get("config") or {}).get("name", "?")
            raise ValueError(f"--init {run_dir}: its {theirs!r} {self.task.what} does not fit this run's "
                             f"{self.task.config.name!r} config ({str(err).splitlines()[0]}); leave --config out "
                             f"to take the init run's") from None
