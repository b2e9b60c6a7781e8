"""A store that cannot be reached: every command that reads or writes it ends within a bound with
exit 2 and one line naming the store's failure, never a traceback (S3's deadlines and bounded
retries: ``pipeline.format.storage.S3_DEFAULTS``)."""

import json
import socket
import subprocess
import sys
import time

import pytest

from conftest import SAMPLE_CORPUS

pytest.importorskip("s3fs")
LATO = [sys.executable, "-m", "pipeline.cli"]
BOUND_S = 45  # the documented ~20 s per call, with the interpreter's start and a loaded CI machine


@pytest.fixture
def unreachable(tmp_path):
    """Storage options of an S3 endpoint on a loopback port nothing listens on."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    path = tmp_path / "s3.json"
    path.write_text(json.dumps({"key": "k", "secret": "s", "client_kwargs": {"endpoint_url": f"http://127.0.0.1:{port}",
                                                                             "region_name": "us-east-1"}}))
    return ["--storage-options", str(path)]


@pytest.mark.parametrize("command", [
    ["shards", str(SAMPLE_CORPUS / "glb/bevy_Fox.glb"), "--out", "s3://bucket/run", "--workers", "0", "--quiet"],
    ["verify", "s3://bucket/run"],
    ["train-flow", "latent", "--latents", "s3://bucket/latents", "--config", "tiny", "--out", "RUN", "--quiet"],
], ids=["shards", "verify", "train-flow"])
def test_an_unreachable_store_fails_in_one_line_within_a_bound(unreachable, tmp_path, command):
    command = [str(tmp_path / "run") if c == "RUN" else c for c in command]
    t0 = time.monotonic()
    res = subprocess.run([*LATO, *command, *unreachable], capture_output=True, text=True, timeout=300)
    seconds = time.monotonic() - t0
    err = res.stderr.strip()
    assert res.returncode == 2 and "Traceback" not in err and len(err.splitlines()) == 1, err[-2000:]
    assert "the store failed" in err or "cannot read" in err, err
    assert seconds < BOUND_S, f"{seconds:.0f} s"


def test_a_misspelt_storage_option_is_refused_in_one_line(unreachable, tmp_path):
    res = subprocess.run([*LATO, "verify", "s3://bucket/run", *unreachable, "--storage-option", "anonn=true"],
                         capture_output=True, text=True, timeout=120)
    err = res.stderr.strip()
    assert res.returncode == 2 and "Traceback" not in err and len(err.splitlines()) == 1, err[-2000:]
    assert "a storage option is not one the store takes" in err and "anonn" in err, err
