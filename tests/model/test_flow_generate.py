"""Generation: mesh validation and files, the samplers on real (tiny) models, and the CLI end to end
(train-flow from a manifest, generate, remesh) with a tiny untrained VAE run."""

import json
import struct

import numpy as np
import pytest
import torch

from conftest import tetrahedron, write_obj
from lato_model.configs import load_config
from lato_model.flow.sampler import SamplerConfig
from lato_model.infer.generate import decode_mesh, sample_latents, sample_structure, structure_of_mesh
from lato_model.infer.meshfile import mesh_summary, validate_mesh, write_glb, write_mesh
from lato_model.infer.meshfile import write_obj as write_obj_file
from lato_model.models.latent_flow import LatentStats
from lato_model.models.vae import TVoxelVAE
from lato_model.train.common import save_checkpoint
from lato_model.train.flow import FlowAsset, FlowRun, build_model, load_flow_run, train_flow
from loader.loader_fixtures import run_dir  # noqa: F401 (fixture: a small shards run of the bundled corpus)
from pipeline.io.readers import read_obj

R = 16


def shell(radius, res=R):
    g = np.stack(np.meshgrid(*(np.arange(res),) * 3, indexing="ij"), -1).reshape(-1, 3)
    return g[np.abs(np.linalg.norm(g + 0.5 - res / 2, axis=1) - radius) < 0.9].astype(np.int32)


def test_validate_mesh_names_each_problem():
    v, f = tetrahedron()
    assert validate_mesh(v, f) == []
    assert validate_mesh(v, f[:0]) == ["the mesh has no faces"]
    assert "outside" in validate_mesh(v, np.array([[0, 1, 4]]))[0]
    assert "degenerate" in validate_mesh(v, np.array([[0, 1, 1]]))[0]
    line = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float)
    assert "degenerate" in validate_mesh(line, np.array([[0, 1, 2]]))[0]
    bad = v.copy()
    bad[0, 0] = np.nan
    assert "not finite" in validate_mesh(bad, f)[0]


def test_mesh_summary():
    v, f = tetrahedron()
    assert mesh_summary(v, f) == {"vertices": 4, "faces": 4, "components": 1, "watertight": True}
    two = np.concatenate([v, v + 5])
    s = mesh_summary(two, np.concatenate([f[:3], f[:3] + 4]))
    assert s["components"] == 2 and not s["watertight"]


def test_obj_and_glb_files_round_trip(tmp_path):
    import trimesh

    v, f = tetrahedron()
    v = v.astype(np.float32)
    rv, rf, _ = read_obj(open(write_obj_file(str(tmp_path / "t.obj"), v, f), "rb").read())
    assert np.allclose(rv, v) and np.array_equal(rf, f)
    path = write_glb(str(tmp_path / "t.glb"), v, f)
    data = open(path, "rb").read()
    magic, version, length = struct.unpack("<III", data[:12])
    assert magic == 0x46546C67 and version == 2 and length == len(data) and length % 4 == 0
    m = trimesh.load(path, force="mesh", process=False)
    assert np.allclose(m.vertices, v) and np.array_equal(m.faces, f)
    with pytest.raises(ValueError, match=".obj or .glb"):
        write_mesh(str(tmp_path / "t.ply"), v, f)


def _tiny_run(kind, seed=0, condition=None):
    cfg = load_config("tiny", kind, condition=condition)
    torch.manual_seed(seed)
    model = build_model(cfg)
    for p in model.parameters():  # an untrained adaLN-Zero model outputs 0: give it a non-trivial velocity
        torch.nn.init.normal_(p, std=0.1)
    stats = LatentStats(torch.zeros(8), torch.ones(8)) if kind == "latent" else None
    return FlowRun(kind, model.eval(), cfg, {"base_resolution": R}, stats)


def test_structure_sampler_shape_and_seed():
    run = _tiny_run("structure")
    cfg = SamplerConfig(steps=4)
    a, b, c = (sample_structure(run, 300, s, cfg) for s in (0, 0, 1))
    assert a.ndim == 2 and a.shape[1] == 3 and a.dtype == np.int32
    assert len(a) == 0 or (a.min() >= 0 and a.max() < R)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    unconditional = sample_structure(run, None, 0, SamplerConfig(steps=4, guidance=3.0))
    assert unconditional.shape[1] == 3


def test_unconditional_structure_ignores_the_requested_count():
    run = _tiny_run("structure", condition="none")
    cfg = SamplerConfig(steps=4, guidance=3.0)
    a, b = sample_structure(run, 30, 0, cfg), sample_structure(run, 3000, 0, cfg)
    assert np.array_equal(a, b) and np.array_equal(a, sample_structure(run, None, 0, cfg))
    conditioned = _tiny_run("structure")  # the same draw with c_v: the count changes the structure
    assert not np.array_equal(sample_structure(conditioned, 30, 0, cfg), sample_structure(conditioned, 3000, 0, cfg))


def test_latent_sampler_shape_and_seed():
    run = _tiny_run("latent")
    vox = shell(4.0)
    cfg = SamplerConfig(steps=4, guidance=2.0)
    a, b, c = (sample_latents(run, vox, R, 200, s, cfg) for s in (0, 0, 1))
    assert a.feats.shape == (len(vox), 8) and a.batch_size == 1 and a.resolution == R
    assert torch.equal(a.feats, b.feats) and not torch.equal(a.feats, c.feats)
    # rows follow the (sorted) coordinates whatever order the voxels come in
    shuffled = sample_latents(run, vox[::-1].copy(), R, 200, 0, cfg)
    assert torch.equal(shuffled.coords, a.coords)


# ---------------------------------------------------------------- the CLI end to end


def _tiny_vae_config():
    """The tiny VAE scoring k-nearest candidate pairs only: an untrained connection head accepts about
    half of all pairs, whose 3-cycles would not fit in memory."""
    return load_config("tiny", all_pairs_max_vertices=0, knn_candidates=4, edge_threshold=0.6)


def _vae_run(path):
    """A tiny untrained VAE saved as `lato train-vae` saves a run."""
    cfg = _tiny_vae_config()
    torch.manual_seed(0)
    save_checkpoint(str(path / "checkpoint.pt"), model=TVoxelVAE(cfg), config=cfg.to_dict())
    (path / "config.json").write_text(json.dumps(cfg.to_dict()))
    return str(path)


def _synthetic_runs(tmp_path, vae_dir):
    data = [FlowAsset(f"a{i}", shell(2.0 + 2 * i), 40 + 30 * i, np.random.default_rng(i).normal(
        size=(len(shell(2.0 + 2 * i)), 8)).astype(np.float32)) for i in range(2)]
    for kind in ("structure", "latent"):
        train_flow(load_config("tiny", kind, steps=2), data, str(tmp_path / kind), base_resolution=R,
                   show_progress=False, info={"vae": vae_dir})
    return str(tmp_path / "structure"), str(tmp_path / "latent")


def test_decode_gives_a_valid_indexed_mesh(tmp_path):
    vae = TVoxelVAE(_tiny_vae_config()).eval()
    run = _tiny_run("latent")
    v, f, counts = decode_mesh(vae, sample_latents(run, shell(4.0), R, 100, 0, SamplerConfig(steps=2)))
    assert v.dtype == np.float32 and f.dtype == np.int32
    assert counts["decoded_vertices"] > 0 and not counts.get("edge_graph_too_dense")
    assert len(v) == 0 or (np.abs(v).max() <= 0.5 and f.max() < len(v))
    assert len(f) == 0 or validate_mesh(v, f) == []
    assert counts["decoded_vertices"] >= len(v)
    dense = TVoxelVAE(load_config("tiny", edge_threshold=0.0)).eval()  # every candidate pair is an edge
    v, f, counts = decode_mesh(dense, sample_latents(run, shell(4.0), R, 100, 0, SamplerConfig(steps=2)))
    assert counts["edge_graph_too_dense"] and len(f) == 0


def test_generate_command_writes_meshes_and_jsonl(tmp_path):
    from pipeline.cli import main

    vae = _vae_run(tmp_path / "vae")
    structure, latent = _synthetic_runs(tmp_path, vae)
    out = tmp_path / "gen"
    rc = main(["generate", "--vae", vae, "--structure", structure, "--latent", latent, "--n", "2", "--vertices", "60",
               "--seed", "3", "--steps", "3", "--out", str(out)])
    records = [json.loads(line) for line in (out / "generated.jsonl").read_text().splitlines()]
    assert len(records) == 2 and rc == (0 if all(r["valid"] for r in records) else 1)
    for r in records:
        assert {"mesh", "vertices", "faces", "components", "watertight", "seconds", "target_vertices"} <= set(r)
        assert r["target_vertices"] == 60
        if r["valid"]:
            v, f, _ = read_obj((out / r["mesh"]).read_bytes())
            assert len(f) == r["faces"] > 0 and validate_mesh(v, f) == []
        else:
            assert r["mesh"] is None and r["problems"]


def test_remesh_writes_back_in_input_units(tmp_path):
    from pipeline.cli import main

    vae = _vae_run(tmp_path / "vae")
    _, latent = _synthetic_runs(tmp_path, vae)
    v, f = tetrahedron()
    src = write_obj(tmp_path / "in.obj", v * 10.0 + 5.0, f)  # extent 10, min corner 5
    out = tmp_path / "out.obj"
    rc = main(["remesh", src, "--vae", vae, "--latent", latent, "--vertices", "30", "--steps", "2",
               "--metric-points", "2000",
               "--out", str(out)])
    if rc == 0:
        rv, rf, _ = read_obj(out.read_bytes())
        assert len(rf) > 0
        assert rv.min() >= 5.0 - 10.0 / R and rv.max() <= 15.0 + 10.0 / R  # inside the input's box, in its units
    else:
        assert rc == 1 and not out.exists()
    assert main(["remesh", str(tmp_path / "missing.obj"), "--vae", vae, "--latent", latent, "--vertices", "30",
                 "--out", str(out)]) == 2


def test_structure_of_mesh_is_the_surface():
    v, f = tetrahedron()
    vox = structure_of_mesh(v - 0.5, f, R)
    assert len(vox) > 0 and vox.min() >= 0 and vox.max() < R
    assert vox.shape[1] == 3 and len(vox) < R ** 3 // 2  # a surface, not a volume


def test_train_flow_command_from_a_manifest(tmp_path, run_dir):  # noqa: F811 (the fixture)
    from pipeline.cli import main

    manifest = str(run_dir / "manifest.json")
    out = tmp_path / "s"
    assert main(["train-flow", "structure", "--manifest", manifest, "--vae", "tiny", "--config", "tiny",
                 "--steps", "2", "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "config.json").read_text())
    assert doc["base_resolution"] == 16 and doc["data"]["assets"] == 14 and (out / "checkpoint.pt").exists()
    assert "asset_ids" not in doc and len(doc["data"]["shards_sha256"]) == 64
    assert main(["train-flow", "structure", "--manifest", manifest, "--vae", "tiny", "--config", "tiny",
                 "--steps", "2", "--out", str(out), "--quiet"]) == 2  # exists: needs --resume
    assert main(["train-flow", "structure", "--manifest", manifest, "--vae", "tiny", "--config", "tiny",
                 "--steps", "2", "--out", str(run_dir), "--quiet"]) == 2  # the dataset folder itself
    assert not (run_dir / "checkpoint.pt").exists()
    assert main(["train-flow", "structure", "--manifest", manifest, "--vae", "tiny", "--config", "tiny",
                 "--steps", "3", "--out", str(out), "--quiet", "--resume"]) == 0
    assert main(["train-flow", "structure", "--manifest", manifest, "--vae", "tiny", "--config", "tiny",
                 "--steps", "4", "--out", str(out), "--quiet", "--resume", "--condition", "none"]) == 2  # not its own
    out = tmp_path / "u"
    assert main(["train-flow", "structure", "--manifest", manifest, "--vae", "tiny", "--config", "tiny",
                 "--steps", "2", "--out", str(out), "--quiet", "--condition", "none"]) == 0
    assert json.loads((out / "config.json").read_text())["train"]["model"]["condition"] == "none"
    assert load_flow_run(str(out), "structure").model.c_embed is None
    vae = _vae_run(tmp_path / "vae")
    out, latents = tmp_path / "l", tmp_path / "latents"
    assert main(["encode", "--vae", vae, "--data", manifest, "--out", str(latents), "--quiet"]) == 0
    assert main(["train-flow", "latent", "--latents", str(latents), "--config", "tiny",
                 "--steps", "2", "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "config.json").read_text())
    assert len(doc["latent_stats"]["std"]) == 8 and all(s > 0 for s in doc["latent_stats"]["std"])
    identity = json.loads((latents / "latents.json").read_text())["identity"]
    assert doc["vae"] == vae and doc["data"]["identity"] == identity
    assert main(["train-flow", "latent", "--latents", str(latents), "--vae", str(tmp_path), "--config", "tiny",
                 "--steps", "2", "--out", str(tmp_path / "x"), "--quiet"]) == 2  # not the set's VAE
