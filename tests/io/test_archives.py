"""Assets read in place from inside zip / tar / tar.gz archives (Objaverse-XL's repository archives)."""

import io
import os
import shutil
import signal
import tarfile
import zipfile

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conftest import SAMPLE_CORPUS
from pipeline.cli import main
from pipeline.errors import AssetError
from pipeline.format import layout
from pipeline.io import archive
from pipeline.io.load import load_asset

# a repository of the bundled corpus: a GLB, a glTF with its external buffer (read from the same
# archive), an OBJ and an STL
_CHAIR = "gltf/godot_plastic_monobloc_chair/plastic_monobloc_chair_01"
REPO_FILES = {
    "models/nested.glb": "glb/trimesh_nested.glb",
    "models/chair/plastic_monobloc_chair_01_1k.gltf": f"{_CHAIR}_1k.gltf",
    "models/chair/plastic_monobloc_chair_01.bin": f"{_CHAIR}.bin",
    "assets/chair.obj": "obj/trimesh_chair_model24765.obj",
    "assets/deep/soup.stl": "stl/trimesh_soup.stl",
}
OBJECTS = ["models/nested.glb", "models/chair/plastic_monobloc_chair_01_1k.gltf", "assets/chair.obj",
           "assets/deep/soup.stl"]
FORMATS = ["zip", "tar", "tar.gz"]


def make_repo(folder):
    """<folder>/<repo>/... : the repository as the downloader clones it."""
    repo = folder / "chairs"
    for member, src in REPO_FILES.items():
        (repo / member).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(SAMPLE_CORPUS / src, repo / member)
    return repo


def archive_repo(repo, fmt):
    """The downloader's layouts: zip members relative to the repository root, tar members under its name."""
    if fmt == "zip":
        return shutil.make_archive(str(repo), "zip", str(repo))
    target = f"{repo}.{fmt}"
    with tarfile.open(target, "w:gz" if fmt == "tar.gz" else "w") as tf:
        tf.add(str(repo), arcname=repo.name)
    return target


@pytest.mark.parametrize("fmt", FORMATS)
def test_members_read_the_same_bytes_and_meshes_as_the_files(tmp_path, fmt):
    repo = make_repo(tmp_path / "src")
    path = archive_repo(repo, fmt)
    for member in REPO_FILES:
        assert archive.read_member(f"{path}/{member}", 1 << 30) == (repo / member).read_bytes()
    for member in OBJECTS:
        a, b = load_asset(f"{path}/{member}", max_bytes=1 << 30), load_asset(str(repo / member), max_bytes=1 << 30)
        assert (a.vertices == b.vertices).all() and (a.faces == b.faces).all() and a.format == b.format


def test_a_tar_gz_member_is_read_from_a_checkpoint_not_from_the_start(tmp_path, monkeypatch):
    monkeypatch.setattr(archive, "GZIP_SPAN", 1 << 14)
    folder = tmp_path / "big"
    folder.mkdir()
    blobs = {f"f{i}.bin": os.urandom(50_000) for i in range(40)}
    for name, data in blobs.items():
        (folder / name).write_bytes(data)
    with tarfile.open(tmp_path / "big.tar.gz", "w:gz") as tf:
        tf.add(str(folder), arcname="big")
    path = str(tmp_path / "big.tar.gz")
    opened = archive.open_archive(path)
    assert len(opened._file._points) > 20  # a checkpoint per 64 KiB chunk of the stream (span 16 KiB)
    raw, read = opened._file._raw, []
    real_read = raw.read
    monkeypatch.setattr(raw, "read", lambda n=-1: read.append(n) or real_read(n))
    for name in reversed(list(blobs)):  # backwards: every read restarts at a checkpoint
        assert archive.read_member(f"{path}/{name}", 1 << 30) == blobs[name]
    size = os.path.getsize(path)
    assert sum(read) < 3 * size  # from the start each time would be about 20 times the archive
    assert archive.open_archive(path) is opened  # the index is kept per process


def _zip_with(tmp_path, name, writer):
    path = tmp_path / f"{name}.zip"
    with zipfile.ZipFile(path, "w") as zf:
        writer(zf)
    return str(path)


def test_hostile_members_fail_with_their_reason(tmp_path):
    obj = (SAMPLE_CORPUS / "obj/trimesh_negative_indices.obj").read_bytes()

    def write(zf):
        zf.writestr("ok.obj", obj)
        zf.writestr("../escape.obj", obj)
        link = zipfile.ZipInfo("link.obj")
        link.external_attr = (0o120777 << 16)  # a symlink member
        zf.writestr(link, "/etc/passwd")
        zf.writestr("bomb.obj", b"v 0 0 0\n" + b" " * (4 << 20), compress_type=zipfile.ZIP_DEFLATED)
    path = _zip_with(tmp_path, "hostile", write)
    assert load_asset(f"{path}/ok.obj", max_bytes=1 << 20).faces.shape[1] == 3
    with pytest.raises(AssetError, match="outside the archive"):
        load_asset(f"{path}/../escape.obj", max_bytes=1 << 20)
    with pytest.raises(AssetError, match="link in the archive; refused"):
        load_asset(f"{path}/link.obj", max_bytes=1 << 20)
    with pytest.raises(AssetError, match="over the size guard"):
        load_asset(f"{path}/bomb.obj", max_bytes=1 << 20)
    with pytest.raises(AssetError, match="not found in archive"):
        load_asset(f"{path}/missing.obj", max_bytes=1 << 20)


def test_a_zip_whose_header_lies_about_its_size_stops_at_the_guard(tmp_path):
    path = _zip_with(tmp_path, "liar", lambda zf: zf.writestr("big.obj", b"v 0 0 0\n" * (1 << 18),
                                                             compress_type=zipfile.ZIP_DEFLATED))
    data = bytearray(open(path, "rb").read())
    # shrink the declared uncompressed size in the central directory (and the local header) to 100 bytes
    for sig, offset in ((b"PK\x03\x04", 22), (b"PK\x01\x02", 24)):
        at = data.find(sig)
        data[at + offset:at + offset + 4] = (100).to_bytes(4, "little")
    open(path, "wb").write(bytes(data))
    archive._OPEN.clear()
    with pytest.raises(AssetError):
        load_asset(f"{path}/big.obj", max_bytes=1 << 20)


def test_tar_links_and_escapes_are_refused(tmp_path):
    path = tmp_path / "links.tar"
    with tarfile.open(path, "w") as tf:
        for name, kind in (("links/sym.obj", tarfile.SYMTYPE), ("links/hard.obj", tarfile.LNKTYPE)):
            info = tarfile.TarInfo(name)
            info.type, info.linkname = kind, "/etc/passwd"
            tf.addfile(info)
        data = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
        info = tarfile.TarInfo("links/real.obj")
        info.size = len(data)
        tf.addfile(info, io.BytesIO(data))
    for name in ("sym.obj", "hard.obj"):
        with pytest.raises(AssetError, match="link in the archive; refused"):
            load_asset(f"{path}/{name}", max_bytes=1 << 20)
    assert len(load_asset(f"{path}/real.obj", max_bytes=1 << 20).faces) == 1


def test_a_gltf_buffer_outside_the_members_folder_is_refused(tmp_path):
    gltf = (SAMPLE_CORPUS / REPO_FILES["models/chair/plastic_monobloc_chair_01_1k.gltf"]).read_text()
    gltf = gltf.replace('"plastic_monobloc_chair_01.bin"', '"../chair.bin"')
    buf = (SAMPLE_CORPUS / REPO_FILES["models/chair/plastic_monobloc_chair_01.bin"]).read_bytes()

    def write(zf):
        zf.writestr("models/chair/c.gltf", gltf)
        zf.writestr("models/chair.bin", buf)
    path = _zip_with(tmp_path, "escape", write)
    with pytest.raises(AssetError, match="outside the asset's folder"):
        load_asset(f"{path}/models/chair/c.gltf", max_bytes=1 << 30)


def test_member_paths_are_found_only_below_an_archive(tmp_path):
    repo = make_repo(tmp_path)
    path = archive_repo(repo, "zip")
    assert archive.split_member(f"{path}/models/nested.glb") == archive.MemberPath(path, "models/nested.glb")
    assert archive.split_member(str(repo / "models/nested.glb")) is None  # a real file
    assert archive.split_member(str(tmp_path / "nothing" / "x.glb")) is None
    assert archive.split_member("s3://bucket/a.zip/x.glb") is None


@pytest.mark.parametrize("fmt", FORMATS)
def test_a_forked_child_and_its_parent_read_one_archive_at_once(tmp_path, fmt):
    # a per-asset child inherits the archive's index and its open descriptor from the process that
    # built it: reads by both at once must not move each other's file offset
    repo = make_repo(tmp_path)
    path = archive_repo(repo, fmt)
    members = [(m, (repo / m).read_bytes()) for m in ("assets/chair.obj", "models/nested.glb")]
    archive.open_archive(path)  # the index, built before the fork

    def reads(order):  # each member in turn (a .tar.gz's reads then go back to its compressed bytes)
        try:
            return all(archive.read_member(f"{path}/{m}", 1 << 30) == want for _ in range(300) for m, want in order)
        except AssetError:  # a member that fails to inflate: another process moved the offset
            return False

    pid = os.fork()
    if pid == 0:  # the child: it leaves by os._exit, whatever happens, never back into pytest
        ok = False
        try:
            ok = reads(members)
        finally:
            os._exit(0 if ok else 1)
    try:
        parent_ok = reads(members[::-1])
    finally:
        _, status = os.waitpid(pid, 0)
    assert parent_ok and os.waitstatus_to_exitcode(status) == 0


def test_a_child_forked_while_another_thread_reads_an_archive_reads_it_too(tmp_path):
    repo = make_repo(tmp_path)
    path = archive_repo(repo, "zip")
    opened = archive.open_archive(path)
    want = (repo / "assets/chair.obj").read_bytes()
    with opened._lock:  # as if another thread of this process were inside a read at the fork
        pid = os.fork()
        if pid == 0:
            ok = False
            try:
                signal.alarm(20)  # a lock held for ever would hang here
                ok = archive.read_member(f"{path}/assets/chair.obj", 1 << 30) == want
            finally:
                os._exit(0 if ok else 1)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0


def _xl_parquet(folder, paths):
    rows = [{"fileIdentifier": f"https://github.com/o/chairs/blob/main/{p.split('/', 3)[-1]}", "source": "github",
             "license": "MIT", "sha256": "0" * 64, "local_path": p} for p in paths]
    target = folder / "metadata.parquet"
    pq.write_table(pa.Table.from_pylist(rows), target)
    return target


def _run(inputs, out):
    return main(["shards", str(inputs), "--out", str(out), "--points", "2000", "--workers", "0", "--quiet",
                 "--max-failed", "-1"])


def _rows(out):
    rows = layout.read_assets(str(out))
    for r in rows:
        for k in ("path", "seconds", "sample_seconds", "normalize_seconds"):
            r.pop(k, None)
    return sorted(rows, key=lambda r: r["uid"])


def _files(out):
    found = {}
    for sub in ("meshes", "shards"):
        for name in sorted(os.listdir(out / sub)):
            found[f"{sub}/{name}"] = (out / sub / name).read_bytes()
    return found


@pytest.mark.parametrize("fmt", FORMATS)
def test_objaverse_xl_archives_give_the_rows_meshes_and_shards_of_the_extracted_files(tmp_path, fmt):
    xl = tmp_path / "xl"
    repos = xl / "repos" / "o"
    repos.mkdir(parents=True)
    repo = make_repo(repos)
    extracted = _xl_parquet(xl, [f"repos/o/chairs/{m}" for m in OBJECTS] + ["repos/o/chairs/gone.glb"])
    assert _run(extracted, tmp_path / "files") == 0
    path = archive_repo(repo, fmt)
    shutil.rmtree(repo)
    packed = _xl_parquet(xl, [f"repos/o/chairs.{fmt}/{m}" for m in OBJECTS] + [f"repos/o/chairs.{fmt}/gone.glb"])
    assert os.path.isfile(path)
    assert _run(packed, tmp_path / "packed") == 0
    files, packed_rows = _rows(tmp_path / "files"), _rows(tmp_path / "packed")
    assert [r["status"] for r in packed_rows].count("ok") == len(OBJECTS)
    for a, b in zip(files, packed_rows):
        if a["status"] == "failed":  # the missing object: named as missing either way
            assert "not found" in a["reason"] and "not found" in b["reason"]
            continue
        assert a == b
    assert _files(tmp_path / "files") == _files(tmp_path / "packed")
    # a resume keeps every row; so does one after the archive was touched (its members' bytes decide)
    assert _run(packed, tmp_path / "packed") == 0
    assert _rows(tmp_path / "packed") == packed_rows
    os.utime(path, ns=(1, 1))
    assert _run(packed, tmp_path / "packed") == 0
    assert _rows(tmp_path / "packed") == packed_rows
    # a member changed inside a rewritten archive (another size): that object alone is redone
    repo = make_repo(repos)
    shutil.copy(SAMPLE_CORPUS / "obj/trimesh_negative_indices.obj", repo / "assets/chair.obj")
    os.remove(path)
    archive_repo(repo, fmt)
    shutil.rmtree(repo)
    assert _run(packed, tmp_path / "packed") == 0
    changed = [(a["uid"], a["source_sha256"] != b["source_sha256"])
               for a, b in zip(packed_rows, _rows(tmp_path / "packed"))]
    assert [uid.endswith("chair.obj") for uid, _ in changed] == [c for _, c in changed]


SCENE_FILES = ["scene.fbx", "scene.dae", "scene.usda", "scene.usdc", "scene.usdz", "scene.abc"]
ROOT_USDA = """#usda 1.0
(
    upAxis = "Y"
    metersPerUnit = 1
)
def "A" (
    prepend references = @./parts/tri.usda@</Tri>
)
{
}
"""
PART_USDA = """#usda 1.0
def Mesh "Tri"
{
    int[] faceVertexCounts = [3]
    int[] faceVertexIndices = [0, 1, 2]
    point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]
}
"""


@pytest.mark.parametrize("fmt", FORMATS)
def test_scene_formats_and_their_companion_layers_read_from_archives(tmp_path, monkeypatch, fmt):
    from scenes import scene_path

    monkeypatch.delenv("LATO_BLENDER", raising=False)
    repo = tmp_path / "scenes"
    (repo / "usd" / "parts").mkdir(parents=True)
    for name in SCENE_FILES:
        shutil.copy(scene_path(name), repo / name)
    (repo / "usd" / "root.usda").write_text(ROOT_USDA)
    (repo / "usd" / "parts" / "tri.usda").write_text(PART_USDA)
    path = archive_repo(repo, fmt)
    for name in SCENE_FILES + ["usd/root.usda"]:
        a = load_asset(f"{path}/{name}", max_bytes=1 << 30)
        b = load_asset(str(repo / name), max_bytes=1 << 30)
        assert (a.vertices == b.vertices).all() and (a.faces == b.faces).all(), name
        assert a.skipped_primitives == b.skipped_primitives, name
    assert len(load_asset(f"{path}/usd/root.usda", max_bytes=1 << 30).faces) == 1  # the reference was read
