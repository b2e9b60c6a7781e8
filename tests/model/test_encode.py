"""``lato encode`` and the latent set: what it holds (the posterior on the loader's active voxels, the
exact channel statistics), verify, the same bytes with any number of workers, resume after
``kill -9``, a bad shard failing alone, object storage; the latent flow streamed from it (the same
losses as in memory, exact resume, a resume on other data refused)."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from vae_fixtures import plate_mesh, write_obj

from lato_model.configs import load_config
from lato_model.infer.encode import EncodeOptions, encode_dataset
from lato_model.models.latent_flow import LatentStats
from lato_model.models.vae import TVoxelVAE
from lato_model.train.common import save_checkpoint
from lato_model.train.flow import FlowAsset, LatentSetData, LatentTask, asset_batch, build_model, train_flow
from lato_model.train.trainer import step_generator
from pipeline.cli import main
from pipeline.format.latents import load_latents_manifest
from pipeline.format.verify import verify
from pipeline.loader import StreamingLatentDataset, StreamingMeshDataset, collate_latents

N_ASSETS = 8


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A dataset of 8 plates, one shard each (so 8 pieces), and a tiny VAE run (untrained, saved as
    `lato train-vae` saves one)."""
    base = tmp_path_factory.mktemp("encode")
    paths = [write_obj(base / f"p{i}.obj", *plate_mesh(2 + i % 4, 0.1, i)) for i in range(N_ASSETS)]
    out = base / "data"
    assert main(["shards", *paths, "--out", str(out), "--points", "3000", "--resolution", "32", "--levels", "2",
                 "--workers", "0", "--no-isolate", "--quiet", "--shard-bytes", "1"]) == 0
    cfg = load_config("tiny")
    torch.manual_seed(0)
    vae = base / "vae"
    save_checkpoint(str(vae / "checkpoint.pt"), model=TVoxelVAE(cfg), step=7, config=cfg.to_dict())
    (vae / "config.json").write_text(json.dumps(cfg.to_dict()))
    return {"data": str(out), "vae": str(vae), "base": base}


@pytest.fixture(scope="module")
def latents(data):
    out = data["base"] / "latents"
    summary = encode_dataset(EncodeOptions(data["vae"], data["data"], str(out), show_progress=False))
    assert summary["failed"] == [] and summary["assets"] == N_ASSETS and summary["pieces_run"] == N_ASSETS
    return out


def _files(folder) -> dict:
    return {p: (folder / p).read_bytes() for p in ["latents.json", *sorted(f"latents/{n}" for n in
                                                                             os.listdir(folder / "latents"))]}


def test_the_set_holds_the_posterior_on_the_loaders_voxels_and_exact_stats(data, latents):
    m = load_latents_manifest(str(latents))
    assert verify(str(latents)) == []
    assert m.rows == N_ASSETS and len(m.shards) == N_ASSETS and m.vae["checkpoint_step"] == 7
    assert m.channels == 8 and m.resolution == 16 and len(m.vae["checkpoint_sha256"]) == 64
    from lato_model.train.vae import load_run

    vae = load_run(data["vae"])[0]
    ds = StreamingMeshDataset(data["data"], shuffle=False, **vae.config.loader_options())
    items = {it["asset_id"]: it for it in ds}
    means = []
    for item in StreamingLatentDataset(str(latents), shuffle=False, logvar=True):
        ref = items[item["asset_id"]]
        assert np.array_equal(item["coords"], ref["active_voxels"]) and item["n_vertices"] == ref["n_vertices"]
        assert item["mean"].shape == (len(ref["active_voxels"]), 8) and item["logvar"].shape == item["mean"].shape
        means.append(item["mean"])
    ref = LatentStats.of(torch.from_numpy(np.concatenate(means)))
    stats = LatentSetData(str(latents)).latent_stats()
    assert torch.allclose(stats.mean, ref.mean, atol=1e-6)
    assert torch.allclose(stats.std, ref.std, rtol=1e-3)  # LatentStats.of: the unbiased std; the set: the population's
    all_means = np.concatenate(means).astype(np.float64)
    assert np.allclose(m.stats["std"], all_means.std(0), rtol=1e-9) and np.allclose(m.stats["mean"], all_means.mean(0))


def test_the_same_bytes_with_two_dask_workers_and_after_kill_9(data, latents, tmp_path):
    clean = _files(latents)
    two = tmp_path / "two"
    summary = encode_dataset(EncodeOptions(data["vae"], data["data"], str(two), workers=2, show_progress=False))
    assert summary["pieces_run"] == N_ASSETS and _files(two) == clean
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "encode", "--vae", data["vae"], "--data",
                             data["data"], "--out", str(killed), "--quiet"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    first = killed / "_work" / "encode" / "piece-00000.json"
    deadline = time.monotonic() + 120
    while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (killed / "latents.json").exists(), "the run ended before it could be killed"
    assert main(["encode", "--vae", data["vae"], "--data", data["data"], "--out", str(killed), "--quiet"]) == 0
    assert _files(killed) == clean
    # a committed piece whose file changed is redone, the rest reused
    (killed / "latents" / "latents-00003.parquet").write_bytes(b"garbage")
    summary = encode_dataset(EncodeOptions(data["vae"], data["data"], str(killed), show_progress=False))
    assert (summary["pieces_run"], summary["pieces_reused"]) == (1, N_ASSETS - 1) and _files(killed) == clean


def test_one_process_per_device_gives_the_same_bytes(data, latents, tmp_path):
    """--devices: a spawned process per device (two CPU "devices" here), each taking the next piece."""
    out = tmp_path / "devices"
    assert main(["encode", "--vae", data["vae"], "--data", data["data"], "--out", str(out), "--devices", "cpu,cpu",
                 "--quiet"]) == 0
    assert _files(out) == _files(latents)


def test_a_bad_shard_fails_its_piece_alone(data, tmp_path):
    import shutil

    src = tmp_path / "data"
    shutil.copytree(data["data"], src)
    shard = src / "shards" / "shard-00002.parquet"
    good = shard.read_bytes()
    shard.write_bytes(good[:-1] + bytes([good[-1] ^ 1]))  # one byte changed: its sha256 no longer matches
    out = tmp_path / "lat"
    summary = encode_dataset(EncodeOptions(data["vae"], str(src), str(out), show_progress=False))
    assert [f["shard"] for f in summary["failed"]] == ["shards/shard-00002.parquet"]
    assert "sha256" in summary["failed"][0]["reason"] and summary["manifest"] is None
    assert summary["pieces_run"] == N_ASSETS and not (out / "latents.json").exists()
    shard.write_bytes(good)
    summary = encode_dataset(EncodeOptions(data["vae"], str(src), str(out), show_progress=False))
    assert (summary["pieces_run"], summary["pieces_reused"]) == (1, N_ASSETS - 1) and verify(str(out)) == []


def test_verify_names_a_changed_latent_file(latents, tmp_path):
    import shutil

    copy = tmp_path / "set"
    shutil.copytree(latents, copy)
    path = copy / "latents" / "latents-00001.parquet"
    b = bytearray(path.read_bytes())
    b[100] ^= 0xFF
    path.write_bytes(bytes(b))
    problems = verify(str(copy))
    assert len(problems) == 1 and "latents-00001.parquet: sha256 differs" in problems[0]
    doc = json.loads((copy / "latents.json").read_text())
    doc["files"]["latents"] = doc["files"]["latents"][1:]
    (copy / "latents.json").write_text(json.dumps(doc))
    assert any("identity differs" in p for p in verify(str(copy)))


def test_the_streamed_latent_flow_matches_memory_and_resumes_exactly(latents, tmp_path):
    cfg = load_config("tiny", "latent", steps=6, batch_size=3, log_every=1, checkpoint_every=100)
    logs = {}
    for name, memory in (("stream", False), ("memory", True)):
        train_flow(cfg, LatentSetData(str(latents), in_memory=memory), str(tmp_path / name), show_progress=False)
        logs[name] = (tmp_path / name / "log.csv").read_text().splitlines()
    strip = [[",".join(r.split(",")[:-1]) for r in rows] for rows in logs.values()]  # all but sec_per_step
    assert strip[0] == strip[1] and len(strip[0]) == 7
    part = tmp_path / "part"
    train_flow(cfg, LatentSetData(str(latents)), str(part), show_progress=False, stop_after=4)  # mid-epoch (8 assets)
    train_flow(cfg, LatentSetData(str(latents)), str(part), show_progress=False, resume=True)
    a = torch.load(tmp_path / "stream" / "checkpoint.pt", weights_only=True)
    b = torch.load(part / "checkpoint.pt", weights_only=True)
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])


def test_a_streamed_batch_gives_the_in_memory_loss(latents):
    """The loss of a loader batch equals the loss of the same assets held as FlowAssets."""
    data = LatentSetData(str(latents))
    cfg = load_config("tiny", "latent")
    torch.manual_seed(0)
    net = build_model(cfg)
    for p in net.parameters():
        torch.nn.init.normal_(p, std=0.05)
    items = list(StreamingLatentDataset(str(latents), shuffle=False))[:3]
    assets = [FlowAsset(it["asset_id"], it["coords"], it["n_vertices"], it["mean"]) for it in items]
    task = LatentTask(cfg, data)
    streamed = task.loss(net, _stream_batch(collate_latents(items)), 0, "cpu")["loss"]
    memory = task.loss(net, asset_batch(assets, [0, 1, 2], step_generator(0, 0)), 0, "cpu")["loss"]
    assert torch.equal(streamed, memory)


def _stream_batch(batch):
    from lato_model.train.flow import FlowBatch

    return FlowBatch(batch["coords"], batch["mean"], batch["n_vertices"], step_generator(0, 0))


def test_resume_on_another_latent_set_is_refused(data, latents, tmp_path, capsys):
    run = tmp_path / "run"
    base = ["train-flow", "latent", "--config", "tiny", "--steps", "2", "--batch-size", "2", "--out", str(run),
            "--quiet"]
    assert main([*base, "--latents", str(latents)]) == 0
    doc = json.loads((run / "config.json").read_text())
    assert doc["vae_checkpoint_step"] == 7 and doc["data"]["assets"] == N_ASSETS and "asset_ids" not in doc
    other = tmp_path / "other"
    cfg = load_config("tiny")
    torch.manual_seed(1)
    vae2 = tmp_path / "vae2"
    save_checkpoint(str(vae2 / "checkpoint.pt"), model=TVoxelVAE(cfg), step=7, config=cfg.to_dict())
    (vae2 / "config.json").write_text(json.dumps(cfg.to_dict()))
    assert main(["encode", "--vae", str(vae2), "--data", data["data"], "--out", str(other), "--quiet"]) == 0
    capsys.readouterr()
    assert main([*base, "--latents", str(other), "--resume", "--steps", "3"]) == 2
    assert "holds other data than the run trained on" in capsys.readouterr().err
    assert main([*base, "--latents", str(latents), "--resume", "--steps", "3"]) == 0


def test_encode_refuses_what_it_cannot_use(data, latents, tmp_path, capsys):
    assert main(["encode", "--vae", data["vae"], "--data", str(latents), "--out", str(tmp_path / "a")]) == 2
    assert "manifest not found" in capsys.readouterr().err
    assert main(["encode", "--vae", data["data"], "--data", data["data"], "--out", str(tmp_path / "b")]) == 2
    assert "checkpoint" in capsys.readouterr().err
    assert main(["encode", "--vae", data["vae"], "--data", data["data"], "--out", data["data"]]) == 2
    assert "holds an input of `lato encode`" in capsys.readouterr().err


def test_a_dataset_on_s3_encodes_to_s3_and_the_flow_trains_from_it(s3_endpoint, data, latents, tmp_path):
    """`lato encode` from and to object storage: the same files as the local set; verify and the
    latent flow read it in place."""
    pytest.importorskip("s3fs")
    from s3_fixtures import make_bucket, s3_client, s3_options

    client = s3_client(s3_endpoint)
    make_bucket(client, "lato-encode")
    for root, dirs, files in os.walk(data["data"]):
        dirs[:] = [d for d in dirs if d != "_work"]
        for name in files:
            path = os.path.join(root, name)
            client.upload_file(path, "lato-encode", f"data/{os.path.relpath(path, data['data'])}")
    opts = tmp_path / "s3.json"
    opts.write_text(json.dumps(s3_options(s3_endpoint)))
    storage = ["--storage-options", str(opts)]
    assert main(["encode", "--vae", data["vae"], "--data", "s3://lato-encode/data", "--out", "s3://lato-encode/lat",
                 "--quiet", *storage]) == 0
    local = _files(latents)
    for rel, content in local.items():
        got = client.get_object(Bucket="lato-encode", Key=f"lat/{rel}")["Body"].read()
        if rel == "latents.json":  # names the dataset it came from, on s3
            doc, ref = json.loads(got), json.loads(content)
            assert doc["source"]["manifest"] == "s3://lato-encode/data/manifest.json"
            assert doc["identity"] == ref["identity"] and doc["stats"] == ref["stats"]
        else:
            assert got == content, rel
    assert main(["verify", "s3://lato-encode/lat", *storage]) == 0
    assert main(["train-flow", "latent", "--latents", "s3://lato-encode/lat", "--config", "tiny", "--steps", "2",
                 "--batch-size", "2", "--out", str(tmp_path / "run"), "--quiet", *storage]) == 0
