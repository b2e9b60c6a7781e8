"""Flow models and training on tiny configs: shapes, adaLN zero-init, the loss falls, the
autoencoder-latent structure flow, config errors (exact resume: test_trainer.py)."""

import json

import numpy as np
import pytest
import torch
from vae_fixtures import FLOW_R as R
from vae_fixtures import flow_assets as assets
from vae_fixtures import shell, vae_run  # noqa: F401 (the fixture)

from lato_model.configs import TrainConfig, load_config
from lato_model.models.latent_flow import LatentFlow, LatentFlowConfig, LatentStats
from lato_model.models.structure_flow import (
    OccupancyAEConfig,
    OccupancyAutoencoder,
    StructureFlow,
    StructureFlowConfig,
    grid_to_voxels,
    occupancy_grid,
    patchify,
    unpatchify,
)
from lato_model.sparse import SparseTensor
from lato_model.train.flow import (
    AssetData,
    FlowAsset,
    LatentTask,
    StructureTask,
    asset_batch,
    build_model,
    check_resumed_data,
    load_flow_run,
    train_flow,
)


def test_patchify_round_trip_and_occupancy():
    g = torch.randn(2, 3, 8, 8, 8)
    assert patchify(g, 4).shape == (2, 8, 3 * 64)
    assert torch.equal(unpatchify(patchify(g, 4), 4, 3), g)
    vox = torch.tensor([[0, 1, 2, 3], [1, 0, 0, 0], [1, 7, 7, 7]], dtype=torch.int32)
    grid = occupancy_grid(vox, 2, 8)
    assert grid.shape == (2, 1, 8, 8, 8) and float(grid.sum()) == 3 - (2 * 512 - 3)
    assert torch.equal(grid_to_voxels(grid), vox)
    with pytest.raises(ValueError):
        occupancy_grid(vox, 2, 4)


def test_structure_flow_zero_init_and_condition():
    cfg = StructureFlowConfig(resolution=R, patch=4, width=32, depth=2, heads=2, freq_dim=32)
    m = StructureFlow(cfg)
    x, t, c = torch.randn(2, 1, R, R, R), torch.rand(2), torch.tensor([4.0, 6.0])
    out = m(x, t, c)
    assert out.shape == x.shape and float(out.detach().abs().max()) == 0.0  # adaLN-Zero: the output layer starts at 0
    for p in m.parameters():  # give every weight a value so the condition reaches the output
        torch.nn.init.normal_(p, std=0.05)
    a, b = m(x, t, c), m(x, t, torch.tensor([4.0, 9.0]))
    assert torch.equal(a[0], b[0]) and not torch.equal(a[1], b[1])
    null = m(x, t, c, drop=torch.tensor([True, False]))
    assert torch.allclose(null[0], m(x[:1], t[:1], None)[0], atol=1e-6)
    with pytest.raises(ValueError):
        m(torch.randn(2, 1, 8, 8, 8), t, c)


def test_latent_flow_shapes_and_stats():
    cfg = LatentFlowConfig(channels=8, width=32, depth=2, heads=2, window=8, freq_dim=32)
    m = LatentFlow(cfg)
    vox = [shell(3.0), shell(5.0)]
    coords = torch.from_numpy(np.concatenate([np.c_[np.full(len(v), b), v] for b, v in enumerate(vox)])).int()
    x = SparseTensor(coords, torch.randn(len(coords), 8), R, 2)
    assert m(x, torch.rand(2), torch.tensor([3.0, 5.0])).shape == (len(coords), 8)
    with pytest.raises(ValueError, match="one time per asset"):
        m(x, torch.rand(len(coords)), None)
    z = torch.randn(500, 8) * 3 + 2
    s = LatentStats.of(z)
    n = s.normalize(z)
    assert torch.allclose(n.mean(0), torch.zeros(8), atol=1e-5) and torch.allclose(n.std(0), torch.ones(8), atol=1e-5)
    assert torch.allclose(s.denormalize(n), z, atol=1e-5)
    assert torch.equal(LatentStats.from_dict(s.to_dict()).mean, s.mean)


def tiny(kind: str, **kw) -> TrainConfig:
    return load_config("tiny", kind, **kw)


@pytest.mark.parametrize("kind", ["structure", "latent"])
def test_loss_falls_over_a_few_steps(kind):
    cfg = tiny(kind, steps=15, log_every=5, ema_decay=0.0)
    data = assets(8 if kind == "latent" else None)
    torch.manual_seed(0)
    model = build_model(cfg)
    task = (StructureTask if kind == "structure" else LatentTask)(cfg, data, R)
    idx = [0, 1, 2]

    def loss(gen):
        return task.loss(model, asset_batch(data, idx, gen), 0, "cpu")["loss"]

    def fixed_loss():
        with torch.no_grad():
            return float(loss(torch.Generator().manual_seed(123)))

    before = fixed_loss()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for step in range(cfg.optimisation.steps):
        value = loss(torch.Generator().manual_seed(step))
        opt.zero_grad()
        value.backward()
        opt.step()
    assert fixed_loss() < 0.8 * before


def test_structure_flow_on_an_autoencoder_latent(tmp_path):
    ae = OccupancyAutoencoder(OccupancyAEConfig(resolution=R, latent_channels=4, downsample=2, width=8))
    assert ae.encode(torch.ones(1, 1, R, R, R)).shape == (1, 4, 8, 8, 8)
    cfg = tiny("structure", steps=2, autoencoder={"resolution": R, "latent_channels": 4, "downsample": 2, "width": 8},
               autoencoder_steps=3, model={"resolution": 8, "channels": 4, "patch": 2, "width": 32, "depth": 1,
                                           "heads": 2, "freq_dim": 32})
    train_flow(cfg, assets(), str(tmp_path / "run"), base_resolution=R, show_progress=False)
    run = load_flow_run(str(tmp_path / "run"), "structure")
    assert run.autoencoder is not None and (tmp_path / "run" / "autoencoder.pt").exists()


def test_config_errors():
    with pytest.raises(ValueError, match="unknown flow config"):
        load_config("nope", "structure")
    with pytest.raises(ValueError, match="unknown"):
        tiny("structure", model={"resolution": 16, "bogus": 1})
    with pytest.raises(ValueError, match="DINOv2"):
        tiny("structure", model={"resolution": 16, "condition": "image"})
    with pytest.raises(ValueError, match="divisible"):
        tiny("structure", model={"resolution": 15, "patch": 4})
    assert load_config("compact", "latent").model.channels == 16
    assert load_config("paper", "structure").autoencoder.latent_resolution == 16


def test_resume_takes_the_runs_saved_config_and_refuses_another(vae_run, tmp_path, capsys):  # noqa: F811
    """train-flow --resume: the run's own config (--steps re-spans it); a --config, --batch-size,
    --condition or --vae that differs from the run's, or the other kind, is refused naming both values."""
    import json

    from pipeline.cli import main

    out = tmp_path / "s"
    base = ["train-flow", "structure", "--manifest", str(vae_run), "--vae", "tiny", "--out", str(out), "--quiet"]
    assert main([*base, "--config", "tiny", "--steps", "2", "--batch-size", "2"]) == 0
    saved = json.loads((out / "config.json").read_text())
    assert main([*base, "--resume", "--steps", "3"]) == 0  # no --config: the run's own, not compact
    train = json.loads((out / "config.json").read_text())["train"]
    assert train == {**saved["train"], "optimisation": {**saved["train"]["optimisation"], "steps": 3}}
    capsys.readouterr()
    before = (out / "checkpoint.pt").read_bytes()
    for argv, named in [(["--batch-size", "3"], "--batch-size 3 differs from the run's 2"),
                        (["--config", "compact"], "--config compact differs from the run's config"),
                        (["--condition", "none"], "--condition none differs from the run's vertices"),
                        (["--vae", "compact"], "--vae compact differs from the run's tiny"),
                        (["--config", "tiny", "--steps", "3"], None)]:
        assert main([*base, "--resume", *argv]) == (0 if named is None else 2)
        if named is None:  # what matches the run is accepted
            continue
        err = capsys.readouterr().err
        assert named in err and "Traceback" not in err
        assert (out / "checkpoint.pt").read_bytes() == before
    assert main(["train-flow", "latent", "--latents", str(tmp_path / "set"), "--out", str(out), "--resume"]) == 2
    assert "is a structure flow run" in capsys.readouterr().err
    assert main(["train-flow", "latent", "--manifest", str(vae_run), "--out", str(tmp_path / "l")]) == 2  # a dataset
    assert "encode it first with `lato encode" in capsys.readouterr().err
    assert main([*base, "--resume", "--steps", "4", "--config", "tiny", "--batch-size", "2"]) == 0


def test_a_resumed_flow_trains_on_its_own_data():
    """A resume compares the data's identity (its checksums), never a list of asset ids."""
    mine = [FlowAsset("a0", shell(2.0), 10), FlowAsset("a1", shell(3.0), 20)]
    data = AssetData(mine, R)
    doc = {"data": data.identity(), "vae": "V", "vae_config": {"x": 1}}
    assert "asset_ids" not in doc["data"] and len(json.dumps(doc)) < 300
    check_resumed_data(doc, data, {"vae": "V", "vae_config": {"x": 1}}, "RUN/config.json")
    with pytest.raises(ValueError, match="holds other data than the run trained on"):
        check_resumed_data(doc, AssetData(mine[:1], R), {}, "RUN/config.json")
    moved = [FlowAsset("a0", shell(2.0) + 1, 10), mine[1]]  # the same ids, other voxels
    with pytest.raises(ValueError, match="its checksums differ"):
        check_resumed_data(doc, AssetData(moved, R), {}, "RUN/config.json")
    with pytest.raises(ValueError, match="--vae W differs from the run's V"):
        check_resumed_data(doc, data, {"vae": "W"}, "RUN/config.json")
