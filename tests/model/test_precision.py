"""The Trainer's runtime options on the CPU, once for each task (the VAE through the loader, the
structure and the latent flow on in-memory assets), tiny configs:

- ``precision="bf16"``: on a fixed batch (same weights, batch and noise) every loss term is within
  BF16_RTOL of fp32's, the terms are float32, and a run learns with float32 weights and optimiser;
- ``compile``: refused with a clear error when torch.compile cannot start; a compiled run trains
  like the eager one, and its checkpoints load without compile (inductor: marked slow);
- ``optimisation.accumulate``: two micro-batches of b equal one batch of 2b (VAE), micro-batches
  differ and are reproducible, ``--accumulate`` on the command line (exact resume: test_trainer.py).
"""

import math

import pytest
import torch
from vae_fixtures import FLOW_R, flow_assets, one_torch_thread, vae_run  # noqa: F401 (fixtures)

from lato_model.configs import ConfigError, load_config
from lato_model.train.common import CompileError, DistInfo, autocast, load_checkpoint
from lato_model.train.flow import LatentTask, StructureTask, load_flow_run
from lato_model.train.trainer import StepBatches, Task, Trainer, step_generator
from lato_model.train.vae import VAETask, load_run, make_loader

TASKS = ["vae", "structure", "latent"]
# bf16 vs fp32 on a fixed batch, relative, measured here: the VAE's kl 1.0e-3, vertex 4.2e-4, the other
# terms and the total below 1.5e-4, the flows' loss below 4e-5; 1e-2 leaves a margin for other CPUs' bf16
# kernels. Without the float32 casts in the VAE's losses its vertex term was 20 % off and its kl 5-80 %.
BF16_RTOL = 1e-2
LEARN_STEPS = {"vae": 12, "structure": 30, "latent": 30}  # the VAE: 0.5 s a step
COMPILE_RTOL = 1e-4  # compiled vs eager, the same weights and batch (measured: equal to the last digit)


def make_task(kind: str, shards, **overrides) -> Task:
    """The tiny config of ``kind`` as a task (one log row per step): the VAE on the shards run ``shards``,
    a flow on three shells."""
    if kind == "vae":
        return VAETask(load_config("tiny", **{"log_every": 1, "batch_size": 1, **overrides}), str(shards))
    cfg = load_config("tiny", kind, **overrides)
    task = StructureTask if kind == "structure" else LatentTask
    return task(cfg, flow_assets(8 if kind == "latent" else None), FLOW_R)


def initial_model(task: Task, perturb: bool = False) -> torch.nn.Module:
    """The weights the Trainer starts ``task`` from; ``perturb`` adds noise (the flows start with a zero
    output layer, whose loss no precision changes)."""
    torch.manual_seed(task.init_seed)
    model = task.build_model()
    if perturb:
        gen = torch.Generator().manual_seed(1)
        with torch.no_grad():
            for p in model.parameters():
                p.add_(0.05 * torch.randn(p.shape, generator=gen))
    return model


def fixed_batch(kind: str, task: Task, shards):
    """The VAE: the first two assets of the run in order; a flow: None (step 0's batch, see :func:`fixed_loss`)."""
    if kind == "vae":
        return next(iter(make_loader(str(shards), task.config, shuffle=False, batch_size=2)))
    return None


def fixed_loss(task: Task, net, batch, precision: str = "fp32") -> dict:
    """The loss terms of a fixed batch; a flow's is step 0's, drawn anew each call (the same times and noise)."""
    b = batch if batch is not None else task.batches(DistInfo()).batch(0)
    with torch.no_grad(), autocast(precision, "cpu"):
        terms = task.loss(net, b, 0, "cpu")
    assert all(v.dtype == torch.float32 for v in terms.values()), {k: v.dtype for k, v in terms.items()}
    return {k: float(v) for k, v in terms.items()}


def _log(run, column="loss"):
    with open(run / "log.csv") as fh:
        rows = [line.split(",") for line in fh.read().splitlines()]
    col = rows[0].index(column)
    return [float(r[col]) for r in rows[1:]]


def _close(a, b, tol):
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=tol, atol=tol, msg=k)


# ----------------------------------------------------------------------------- bf16


@pytest.mark.parametrize("kind", TASKS)
def test_bf16_loss_is_close_to_fp32_on_a_fixed_batch(kind, vae_run):  # noqa: F811 (the fixture)
    task = make_task(kind, vae_run)
    model = initial_model(task, perturb=True)
    batch = fixed_batch(kind, task, vae_run)
    fp32, bf16 = fixed_loss(task, model, batch), fixed_loss(task, model, batch, "bf16")
    assert fp32.keys() == bf16.keys()
    for k in fp32:
        assert bf16[k] == pytest.approx(fp32[k], rel=BF16_RTOL), k
    assert any(bf16[k] != fp32[k] for k in fp32)  # autocast did run in bf16


@pytest.mark.parametrize("kind", TASKS)
def test_bf16_training_learns_on_float32_weights(kind, vae_run, tmp_path):  # noqa: F811 (the fixture)
    task = make_task(kind, vae_run, steps=LEARN_STEPS[kind], lr=3e-3, checkpoint_every=100)
    batch = fixed_batch(kind, task, vae_run)
    before = fixed_loss(task, initial_model(task), batch)["loss"]
    result = Trainer(task, str(tmp_path / "run"), show_progress=False, precision="bf16").fit()
    after = fixed_loss(task, result.model, batch)["loss"]
    assert math.isfinite(result.final_loss) and after < 0.95 * before, (before, after)
    assert all(p.dtype == torch.float32 for p in result.model.parameters())
    payload = load_checkpoint(str(tmp_path / "run" / "checkpoint.pt"))
    assert all(v.dtype == torch.float32 for s in payload["optimizer"]["state"].values() for v in s.values()
               if v.is_floating_point())
    assert payload["extra"]["trainer"] == {"precision": "bf16", "compile": None, "world_size": 1}


def test_unknown_precision_is_refused():
    with pytest.raises(ValueError, match="precision must be one of"):
        Trainer(make_task("structure", None), "unused", precision="fp16")


# ----------------------------------------------------------------------------- compile


def test_compile_without_a_compiler_is_refused_before_anything_is_written(tmp_path, monkeypatch):
    import torch._inductor.config as inductor_config

    monkeypatch.setattr(inductor_config.cpp, "cxx", ("/nonexistent/c++",))
    out = tmp_path / "run"
    with pytest.raises(CompileError, match="C\\+\\+ compiler.*without --compile"):
        Trainer(make_task("structure", None, steps=1), str(out), show_progress=False, compile=True).fit()
    assert not out.exists()


@pytest.mark.parametrize("kind", ["structure", "latent"])
def test_compiled_run_trains_as_eager_and_saves_plain_weights(kind, vae_run, tmp_path):  # noqa: F811
    """The plumbing with dynamo's own ``eager`` backend (graph capture, no code generation: seconds):
    the same losses and weights as an eager run, checkpoints without ``_orig_mod.``."""
    eager = Trainer(make_task(kind, vae_run, steps=3), str(tmp_path / "eager"), show_progress=False).fit()
    compiled = Trainer(make_task(kind, vae_run, steps=3), str(tmp_path / "compiled"), show_progress=False,
                       compile="eager").fit()
    assert _log(tmp_path / "compiled") == pytest.approx(_log(tmp_path / "eager"), rel=COMPILE_RTOL)
    _close(compiled.model.state_dict(), eager.model.state_dict(), COMPILE_RTOL)
    payload = load_checkpoint(str(tmp_path / "compiled" / "checkpoint.pt"))
    assert not any("_orig_mod" in k for k in payload["model"]) and payload["extra"]["trainer"]["compile"] == "eager"
    assert load_flow_run(str(tmp_path / "compiled"), kind).model is not None


# inductor generates C++ for the flows (2 cores, cold cache: ~50 s each; warm: 10-20 s); for the VAE its
# first step alone took 6 min, so the VAE runs through aot_eager (dynamo's capture and AOT autograd across
# its graph breaks, dynamic row counts, no code generation: ~2.5 min)
SLOW_BACKEND = {"vae": "aot_eager", "structure": True, "latent": True}


@pytest.mark.slow
@pytest.mark.parametrize("kind", TASKS)
def test_compiled_run_matches_eager_and_learns(kind, vae_run, tmp_path):  # noqa: F811 (the fixture)
    """torch.compile (dynamic shapes: the sparse models' row counts differ per batch): the first step's
    loss (the same weights, batch and noise) is eager's, the later ones stay with it, the run learns,
    and its checkpoint loads into a plain model."""
    def fit(name, backend):
        task = make_task(kind, vae_run, steps=LEARN_STEPS[kind], lr=3e-3, checkpoint_every=100)
        return task, Trainer(task, str(tmp_path / name), show_progress=False, compile=backend).fit()

    fit("eager", False)
    task, compiled = fit("compiled", SLOW_BACKEND[kind])
    steps_eager, steps_compiled = _log(tmp_path / "eager"), _log(tmp_path / "compiled")
    assert steps_compiled[0] == pytest.approx(steps_eager[0], rel=COMPILE_RTOL)
    assert steps_compiled == pytest.approx(steps_eager, rel=1e-3)
    batch = fixed_batch(kind, task, vae_run)
    assert fixed_loss(task, compiled.model, batch)["loss"] < 0.95 * fixed_loss(task, initial_model(task), batch)["loss"]
    payload = load_checkpoint(str(tmp_path / "compiled" / "checkpoint.pt"))
    plain = load_run(str(tmp_path / "compiled"))[0] if kind == "vae" else load_flow_run(str(tmp_path / "compiled"))
    assert payload["extra"]["trainer"]["compile"] == ("inductor" if SLOW_BACKEND[kind] is True else "aot_eager")
    _close((plain if kind == "vae" else plain.model).state_dict(),
           (compiled.model if kind == "vae" else compiled.ema).state_dict(), 0.0)


# ----------------------------------------------------------------------------- gradient accumulation


def test_accumulate_is_validated():
    assert load_config("tiny").optimisation.accumulate == 1
    assert load_config("tiny", accumulate=4).optimisation.accumulate == 4
    with pytest.raises(ConfigError, match="accumulate must be >= 1"):
        load_config("tiny", accumulate=0)


def test_two_micro_batches_of_one_equal_one_batch_of_two(vae_run, tmp_path):  # noqa: F811 (the fixture)
    """The VAE's loss is the mean over items, and the loader's order does not depend on the batch size:
    one step of 2 x 1 assets is one step of 1 x 2 (weights, logged loss and gradient norm)."""
    runs = {}
    for name, bs, acc in [("micro", 1, 2), ("whole", 2, 1)]:
        task = make_task("vae", vae_run, steps=1, batch_size=bs, accumulate=acc)
        runs[name] = Trainer(task, str(tmp_path / name), show_progress=False).fit().model.state_dict()
    _close(runs["micro"], runs["whole"], 1e-5)
    for column in ("loss", "grad_norm", "vertex", "kl"):
        assert _log(tmp_path / "micro", column) == pytest.approx(_log(tmp_path / "whole", column), rel=1e-5)


def test_micro_batches_differ_and_are_reproducible():
    source = StepBatches(50, 4, seed=3)

    def draw(step, micro):  # the indices and the loss's first noise value
        idx, gen = source.batch(step, micro=micro)
        return tuple(idx), float(torch.rand(1, generator=gen))

    # micro-batch 0 is the step's batch as without accumulation (runs with accumulate 1 are unchanged)
    assert draw(7, 0) == (tuple(source.batch(7)[0]), float(torch.rand(1, generator=source.batch(7)[1])))
    assert torch.equal(step_generator(3, 7, 0, 0).get_state(), step_generator(3, 7).get_state())
    draws = [draw(7, k) for k in range(4)]
    assert len({d[0] for d in draws}) == 4 and len({d[1] for d in draws}) == 4
    assert draw(7, 2) == draws[2] and draw(8, 1) != draws[1]


def test_cli_accumulate_and_precision_and_resume_refusal(vae_run, tmp_path, capsys):  # noqa: F811 (the fixture)
    import json

    from pipeline.cli import main

    run = tmp_path / "run"
    base = ["train-vae", "--manifest", str(vae_run), "--out", str(run), "--quiet"]
    assert main([*base, "--config", "tiny", "--steps", "1", "--accumulate", "2", "--precision", "bf16"]) == 0
    assert json.loads((run / "config.json").read_text())["optimisation"]["accumulate"] == 2
    assert load_checkpoint(str(run / "checkpoint.pt"))["extra"]["trainer"]["precision"] == "bf16"
    capsys.readouterr()
    assert main([*base, "--resume", "--steps", "2", "--accumulate", "1"]) == 2
    err = capsys.readouterr().err
    assert "--accumulate 1 differs from the run's 2" in err and "Traceback" not in err
    assert main([*base, "--resume", "--steps", "2", "--accumulate", "2"]) == 0  # the run's own value; fp32 now
    payload = load_checkpoint(str(run / "checkpoint.pt"))
    assert payload["step"] == 2 and payload["extra"]["trainer"]["precision"] == "fp32"
