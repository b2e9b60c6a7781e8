"""Absurd model sizes (a config's or a checkpoint's) are refused before anything is allocated: exit 2
and one line naming the model and the memory it would need, no traceback, nothing written."""

import json

import torch
from vae_fixtures import vae_run  # noqa: F401 (the fixture)

from lato_model.configs import load_config
from lato_model.models.vae import TVoxelVAE
from lato_model.train.common import check_model_fits, save_checkpoint
from pipeline.cli import main


def _absurd(task: str, path, **model) -> str:
    doc = load_config("tiny", task).to_dict()
    doc["model"].update(model)
    path.write_text(json.dumps(doc))
    return str(path)


def _one_line(capsys, *needles):
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1 and all(n in err for n in needles), err


def test_a_config_too_big_for_memory_is_refused_before_training(vae_run, tmp_path, capsys):  # noqa: F811
    cfg = _absurd("vae", tmp_path / "vae.json", width=200_000)
    assert main(["train-vae", "--manifest", str(vae_run), "--config", cfg, "--out", str(tmp_path / "v"), "--steps",
                 "1", "--quiet"]) == 2
    _one_line(capsys, "the VAE 'tiny' has", "GiB free on cpu", "width")
    assert not (tmp_path / "v").exists()
    flow = _absurd("structure", tmp_path / "flow.json", width=1_000_000, heads=2)
    assert main(["train-flow", "structure", "--manifest", str(vae_run), "--vae", "tiny", "--config", flow, "--out",
                 str(tmp_path / "f"), "--steps", "1", "--quiet"]) == 2
    _one_line(capsys, "structure flow", "parameters")


def test_a_checkpoint_whose_config_is_absurd_is_refused_on_load(vae_run, tmp_path, capsys):  # noqa: F811
    cfg = load_config("tiny")
    torch.manual_seed(0)
    run = tmp_path / "vae"
    big = load_config(_absurd("vae", tmp_path / "big.json", width=200_000))
    save_checkpoint(str(run / "checkpoint.pt"), model=TVoxelVAE(cfg), config=big.to_dict())
    (run / "config.json").write_text(json.dumps(big.to_dict()))
    assert main(["encode", "--vae", str(run), "--data", str(vae_run), "--out", str(tmp_path / "lat"), "--quiet"]) == 2
    _one_line(capsys, "VAE of", "checkpoint.pt", "parameters")
    assert check_model_fits(lambda: TVoxelVAE(cfg), "tiny VAE") == sum(p.numel() for p in TVoxelVAE(cfg).parameters())
