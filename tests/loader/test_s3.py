"""Remote storage for real: a moto S3 server on loopback (its own process), a run uploaded with
boto3, and training steps reading s3://... through s3fs: the same items as the local copy, and a
corrupted object gives the named error."""

import os

import numpy as np
import pytest
import torch

from pipeline.loader import MeshDataLoader, ShardError, StreamingMeshDataset
from s3_fixtures import make_bucket, s3_client
from s3_fixtures import s3_options as _options

pytest.importorskip("boto3")
pytest.importorskip("s3fs")
FAST = dict(n_knn=2, n_random=2, points_per_asset=256)
BUCKET = "lato-test"


def _upload(endpoint, run_dir, prefix):
    client = s3_client(endpoint)
    make_bucket(client, BUCKET)
    for root, dirs, files in os.walk(run_dir):
        dirs[:] = [d for d in dirs if d != "_work"]
        for name in files:
            path = os.path.join(root, name)
            client.upload_file(path, BUCKET, f"{prefix}/{os.path.relpath(path, run_dir)}")
    return client


def test_s3_items_equal_local_and_train_a_few_steps(s3_endpoint, run_dir):
    _upload(s3_endpoint, run_dir, "run")
    remote = StreamingMeshDataset(f"s3://{BUCKET}/run/manifest.json", storage_options=_options(s3_endpoint), seed=3,
                                  **FAST)
    local = StreamingMeshDataset(run_dir, seed=3, **FAST)
    for a, b in zip(remote, local, strict=True):
        assert a["asset_id"] == b["asset_id"]
        for key in ("features", "points", "active_voxels", "edges", "pairs", "vertices"):
            assert np.array_equal(a[key], b[key]), key
    assert remote._reader.stats["shards_verified"] == len(remote.manifest.shards)

    # a few optimizer steps from s3 with two DataLoader workers
    torch.manual_seed(0)
    net = torch.nn.Linear(15, 1)
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    ds = StreamingMeshDataset(f"s3://{BUCKET}/run", storage_options=_options(s3_endpoint), seed=3, **FAST)
    seen = []
    for step, batch in enumerate(MeshDataLoader(ds, batch_size=2, num_workers=2)):
        loss = net(batch["features"]).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        seen += batch["asset_id"]
        if step == 2:
            break
    assert len(seen) == 6 and ds.state_dict()["sample_in_epoch"] == 6


def test_s3_corrupted_object_is_named(s3_endpoint, run_dir):
    client = _upload(s3_endpoint, run_dir, "bad")
    shard = sorted(os.listdir(run_dir / "shards"))[0]
    key = f"bad/shards/{shard}"
    data = bytearray(client.get_object(Bucket=BUCKET, Key=key)["Body"].read())
    data[len(data) // 2] ^= 0x01
    client.put_object(Bucket=BUCKET, Key=key, Body=bytes(data))
    ds = StreamingMeshDataset(f"s3://{BUCKET}/bad/manifest.json", storage_options=_options(s3_endpoint),
                              shuffle=False, **FAST)
    with pytest.raises(ShardError, match=f"s3://{BUCKET}/{key}: sha256 differs"):
        list(ds)


def test_train_vae_reads_a_manifest_on_s3(s3_endpoint, run_dir, tmp_path):
    """`lato train-vae --manifest s3://...` takes the storage options, as `lato encode` and
    `lato train-flow` do."""
    import json

    from pipeline.cli import main

    _upload(s3_endpoint, run_dir, "train")
    opts = tmp_path / "s3.json"
    opts.write_text(json.dumps(_options(s3_endpoint)))
    assert main(["train-vae", "--manifest", f"s3://{BUCKET}/train", "--config", "tiny", "--steps", "2", "--out",
                 str(tmp_path / "vae"), "--quiet", "--storage-options", str(opts)]) == 0
    assert (tmp_path / "vae" / "checkpoint.pt").exists()
