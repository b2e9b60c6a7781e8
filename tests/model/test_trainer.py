"""The one Trainer, once for each task (the VAE through the loader, the structure and the latent flow
on in-memory assets), on tiny configs: a run stopped and resumed ends exactly where an uninterrupted
one does, and two DDP processes (gloo) train in step and match one process taking both ranks' batches."""

import json
import math
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from vae_fixtures import FLOW_R, flow_assets, one_torch_thread, vae_run  # noqa: F401 (fixtures)

from lato_model.configs import load_config
from lato_model.train.common import DistInfo, load_checkpoint
from lato_model.train.flow import LatentTask, StructureTask, load_flow_run, read_run_config
from lato_model.train.trainer import Task, Trainer
from lato_model.train.vae import VAETask, load_run

TASKS = ["vae", "structure", "latent"]
TOL = {"vae": 1e-5, "structure": 0.0, "latent": 0.0}  # the flows resume bit for bit


def make_task(kind: str, shards, **overrides) -> Task:
    """The tiny config of ``kind`` (one log row per step) as a task: the VAE on the shards run
    ``shards`` (batch 1: its 3 assets make the stop fall mid-epoch), a flow on three shells."""
    if kind == "vae":
        return VAETask(load_config("tiny", **{"log_every": 1, "batch_size": 1, **overrides}), str(shards))
    cfg = load_config("tiny", kind, **overrides)
    task = StructureTask if kind == "structure" else LatentTask
    return task(cfg, flow_assets(8 if kind == "latent" else None), FLOW_R)


def _state(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _close(a, b, tol):
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=tol, atol=tol, msg=k)


def _log(run):
    with open(run / "log.csv") as fh:
        rows = [line.split(",") for line in fh.read().splitlines()]
    col = rows[0].index("loss")
    return [int(r[0]) for r in rows[1:]], [float(r[col]) for r in rows[1:]]


@pytest.mark.parametrize("kind", TASKS)
def test_resume_is_exact(kind, vae_run, tmp_path):  # noqa: F811 (the fixture)
    def fit(out, **kw):
        return Trainer(make_task(kind, vae_run, steps=4, checkpoint_every=3), str(tmp_path / out),
                       show_progress=False).fit(**kw)

    full = fit("a")
    assert full.steps_run == 4 and math.isfinite(full.final_loss)
    assert fit("b", stop_after=2).steps_run == 2
    payload = load_checkpoint(str(tmp_path / "b" / "checkpoint.pt"))
    assert payload["step"] == 2
    if kind == "vae":  # 3 assets, batch 1: the stop falls mid-epoch
        assert payload["loader"]["sample_in_epoch"] == 2
    with pytest.raises(ValueError, match="--resume"):  # a trained run is not overwritten
        fit("b")
    resumed = fit("b", resume=True)
    assert resumed.steps_run == 2
    _close(_state(full.model), _state(resumed.model), TOL[kind])
    if kind != "vae":
        _close(_state(full.ema), _state(resumed.ema), TOL[kind])
    steps_a, loss_a = _log(tmp_path / "a")
    steps_b, loss_b = _log(tmp_path / "b")
    assert steps_a == steps_b == [1, 2, 3, 4]
    assert loss_a == pytest.approx(loss_b, rel=TOL[kind])

    # the run folder reads back as the model it trained (the flows: their EMA weights)
    if kind == "vae":
        model, payload = load_run(str(tmp_path / "b"))
        assert payload["step"] == 4 and not model.training
        _close(_state(model), _state(resumed.model), 0.0)
        return
    raw = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)
    assert raw["step"] == 4 and raw["extra"]["ema"] is not None
    a, b = load_flow_run(str(tmp_path / "a"), kind), load_flow_run(str(tmp_path / "b"), kind)
    _close(_state(a.model), _state(b.model), 0.0)
    _close(_state(a.model), _state(resumed.ema), 0.0)
    if kind == "latent":
        doc = read_run_config(str(tmp_path / "a"))
        assert len(doc["latent_stats"]["mean"]) == 8 and a.stats is not None
    with pytest.raises(ValueError, match="structure flow run|latent flow run"):
        load_flow_run(str(tmp_path / "a"), "latent" if kind == "structure" else "structure")


@pytest.mark.parametrize("kind", TASKS)
def test_resume_with_gradient_accumulation_is_exact(kind, vae_run, tmp_path):  # noqa: F811 (the fixture)
    """accumulate = 2: two micro-batches a step (the VAE's 3 assets: the stop falls mid-epoch, between
    the micro-batches of the next step); a stopped and resumed run ends where an uninterrupted one does."""
    def fit(out, **kw):
        return Trainer(make_task(kind, vae_run, steps=3, checkpoint_every=10, accumulate=2), str(tmp_path / out),
                       show_progress=False).fit(**kw)

    full = fit("a")
    assert fit("b", stop_after=1).steps_run == 1
    if kind == "vae":
        assert load_checkpoint(str(tmp_path / "b" / "checkpoint.pt"))["loader"]["sample_in_epoch"] == 2
    resumed = fit("b", resume=True)
    assert resumed.steps_run == 2
    _close(_state(full.model), _state(resumed.model), TOL[kind])
    assert _log(tmp_path / "a")[1] == pytest.approx(_log(tmp_path / "b")[1], rel=TOL[kind])
    single = Trainer(make_task(kind, vae_run, steps=3, checkpoint_every=10), str(tmp_path / "c"),
                     show_progress=False).fit()  # the micro-batches are not the steps of a plain run
    assert _log(tmp_path / "c")[1] != _log(tmp_path / "a")[1]
    assert math.isfinite(single.final_loss)


# ----------------------------------------------------------------------------- DDP

STEPS = {"vae": 1, "structure": 2, "latent": 2}  # vae: with 3 assets the next global batch differs (2 ranks
                                                  # drop the epoch's tail, 1 process does not)


class BothRanks(Task):
    """One process doing what ``world`` DDP ranks do together: each step the mean of every rank's loss."""

    def __init__(self, inner: Task, world: int):
        self.inner, self.world = inner, world
        self.config, self.what = inner.config, inner.what

    def build_model(self):
        return self.inner.build_model()

    def batches(self, info):
        sources = [self.inner.batches(DistInfo(r, self.world, 0, info.device)) for r in range(self.world)]

        class Each:
            def batch(self, step, micro=0):
                return [s.batch(step, micro=micro) if micro else s.batch(step) for s in sources]

            def state_dict(self):
                return None
        return Each()

    def loss(self, net, batches, step, device):
        losses = [self.inner.loss(net, b, step, device)["loss"] for b in batches]
        return {"loss": sum(losses) / len(losses)}


def _ddp_worker(rank, world, port, kind, shards, out, accumulate=1):
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        torch.set_num_threads(1)
        task = make_task(kind, shards, steps=STEPS[kind], accumulate=accumulate)
        model = Trainer(task, out, info=DistInfo(rank, world, 0, "cpu"), show_progress=False).fit().model
        gathered = [None] * world
        dist.all_gather_object(gathered, {k: v.tolist() for k, v in model.state_dict().items()})
        if rank == 0:
            with open(f"{out}/weights.json", "w") as fh:
                json.dump(gathered, fh)
        dist.barrier()  # neither rank tears gloo down while the other still talks (gloo aborts then)
    finally:
        dist.destroy_process_group()


def _spawn_ddp(kind, shards, out, accumulate=1):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_ddp_worker, args=(2, port, kind, str(shards), str(out), accumulate), nprocs=2, join=True)


@pytest.mark.slow  # two spawned interpreters importing torch, per task
@pytest.mark.parametrize("kind", TASKS)
def test_ddp_two_processes_match_one(kind, vae_run, tmp_path):  # noqa: F811 (the fixture)
    out = tmp_path / "ddp"
    _spawn_ddp(kind, vae_run, out)
    w0, w1 = json.loads((out / "weights.json").read_text())
    assert w0 == w1  # replicas in step
    ddp = {k: torch.tensor(v) for k, v in w0.items()}
    one = Trainer(BothRanks(make_task(kind, vae_run, steps=STEPS[kind]), 2), str(tmp_path / "one"),
                  show_progress=False).fit()
    steps, losses = _log(tmp_path / "one")
    assert _log(out)[0] == steps and _log(out)[1] == pytest.approx(losses, rel=1e-4)  # the loss: mean over ranks
    _close(ddp, _state(one.model), 1e-4)
    if kind == "vae":  # the same global batch as one process reading 2 assets a step
        single = Trainer(make_task(kind, vae_run, steps=1, batch_size=2), str(tmp_path / "batch2"),
                         show_progress=False).fit()
        assert _log(out)[1] == pytest.approx(_log(tmp_path / "batch2")[1], rel=1e-4)
        _close(ddp, _state(single.model), 1e-4)


@pytest.mark.slow  # two spawned interpreters importing torch, per task
@pytest.mark.parametrize("kind", TASKS)
def test_ddp_with_gradient_accumulation_matches_one(kind, vae_run, tmp_path):  # noqa: F811 (the fixture)
    """accumulate = 2 across 2 ranks (no_sync on the first micro-batch, all-reduce with the second):
    the replicas stay in step and equal one process taking both ranks' micro-batches."""
    out = tmp_path / "ddp"
    _spawn_ddp(kind, vae_run, out, accumulate=2)
    w0, w1 = json.loads((out / "weights.json").read_text())
    assert w0 == w1
    one = Trainer(BothRanks(make_task(kind, vae_run, steps=STEPS[kind], accumulate=2), 2), str(tmp_path / "one"),
                  show_progress=False).fit()
    assert _log(out)[1] == pytest.approx(_log(tmp_path / "one")[1], rel=1e-4)
    _close({k: torch.tensor(v) for k, v in w0.items()}, _state(one.model), 1e-4)
