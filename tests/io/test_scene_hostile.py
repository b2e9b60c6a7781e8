"""Damaged scene files (truncated, bytes changed) fail only their own asset, each with a reason that
names the problem: never an ``internal error``, never a crash of the process that runs them."""

import random

import pytest

from pipeline.io.inputs import AssetRef
from pipeline.run.normalize import NormalizeConfig, normalize_asset
from scenes import scene_path

FILES = ["scene.fbx", "scene.dae", "scene.usda", "scene.usdc", "scene.usdz", "scene.abc"]


def _variants(data: bytes, seed: int) -> list[tuple[str, bytes]]:
    rng = random.Random(seed)
    out = [(f"truncated at {f:.0%}", data[:int(len(data) * f)]) for f in (0.1, 0.5, 0.9)]
    for k in range(3):
        mutated = bytearray(data)
        for _ in range(8):
            mutated[rng.randrange(64, len(data))] = rng.randrange(256)
        out.append((f"8 bytes changed ({k})", bytes(mutated)))
    return out


@pytest.mark.parametrize("name", FILES)
def test_damaged_scene_files_fail_alone_with_a_reason(tmp_path, monkeypatch, name):
    monkeypatch.delenv("LATO_BLENDER", raising=False)  # the readers themselves, not the Blender fallback
    data = open(scene_path(name), "rb").read()
    config = NormalizeConfig(timeout_s=60, max_memory_gb=2.0)
    for i, (what, blob) in enumerate(_variants(data, seed=len(name))):
        path = tmp_path / f"{i}-{name}"
        path.write_bytes(blob)
        record, _ = normalize_asset(AssetRef(i, "", str(path), str(path)), config)
        assert record["status"] in ("ok", "failed"), (what, record)
        if record["status"] == "failed":
            reason = record["reason"]
            assert reason.strip() and "internal error" not in reason, (name, what, reason)
    # and the undamaged file still reads in the same process afterwards
    path = tmp_path / name
    path.write_bytes(data)
    record, mesh = normalize_asset(AssetRef(99, "", str(path), str(path)), config)
    assert record["status"] == "ok" and len(mesh.faces) == 44
