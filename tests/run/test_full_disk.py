"""Writing onto a filesystem that refuses the writes (full, read-only): `lato shards`, `lato report`
and `lato train-vae` end with exit 2 and a one-line message, no traceback, no temporary and no lock
left; after space is freed the same command gives the files a clean run gives. On a small tmpfs the
tests mount (root only: skipped with the reason elsewhere)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import SAMPLE_CORPUS

LATO = [sys.executable, "-m", "pipeline.cli"]
INPUTS = [str(SAMPLE_CORPUS / p) for p in ("glb/bevy_Fox.glb", "obj/trimesh_chair_model24765.obj")]


@pytest.fixture
def small_fs(tmp_path):
    """A 4 MiB tmpfs at tmp_path/fs, unmounted after the test."""
    mnt = tmp_path / "fs"
    mnt.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4M", "tmpfs", str(mnt)], capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {res.stderr.strip()[:120]}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _fill(mnt: Path, leave: int) -> Path:
    """A file taking all but ``leave`` bytes of the filesystem."""
    free = os.statvfs(mnt).f_bavail * os.statvfs(mnt).f_frsize
    pad = mnt / "pad"
    pad.write_bytes(b"\0" * max(free - leave, 0))
    return pad


def _lato(*args):
    return subprocess.run([*LATO, *map(str, args)], capture_output=True, text=True, timeout=300)


def _leftovers(folder: Path) -> list[str]:
    return [str(p) for p in folder.rglob("*") if ".tmp" in p.name or p.name.startswith(".lato-lock")]


def _refused(res, what="no space left on the device"):
    err = res.stderr.strip()
    assert res.returncode == 2, (res.returncode, err[-1500:])
    assert "Traceback" not in err and len(err.splitlines()) == 1 and what in err, err


def test_a_full_disk_ends_each_command_cleanly_and_the_rerun_matches(small_fs, tmp_path, run_dir):
    clean = tmp_path / "clean"
    assert _lato("shards", *INPUTS, "--out", clean, "--workers", "0", "--points", "20000", "--quiet").returncode == 0
    pad = _fill(small_fs, 300_000)
    out = small_fs / "out"
    _refused(_lato("shards", *INPUTS, "--out", out, "--workers", "0", "--points", "20000", "--quiet"))
    assert _leftovers(small_fs) == []
    _refused(_lato("report", run_dir, "--out", small_fs / "report.html"))
    assert not (small_fs / "report.html").exists() and _leftovers(small_fs) == []
    _refused(_lato("train-vae", "--manifest", run_dir, "--config", "tiny", "--steps", "2", "--out", small_fs / "vae",
                   "--quiet"))
    assert not (small_fs / "vae" / "checkpoint.pt").exists() and _leftovers(small_fs) == []
    pad.unlink()
    assert _lato("shards", *INPUTS, "--out", out, "--workers", "0", "--points", "20000", "--quiet").returncode == 0
    names = [f"{d}/{n}" for d in ("shards", "meshes") for n in sorted(os.listdir(clean / d))]
    assert names and [f"{d}/{n}" for d in ("shards", "meshes") for n in sorted(os.listdir(out / d))] == names
    for name in names:  # (assets.parquet holds timings: not compared)
        assert (out / name).read_bytes() == (clean / name).read_bytes(), name


def test_a_read_only_filesystem_is_refused_in_one_line(small_fs):
    (small_fs / "out").mkdir()
    subprocess.run(["mount", "-o", "remount,ro", str(small_fs)], check=True)
    _refused(_lato("shards", *INPUTS[:1], "--out", small_fs / "out", "--workers", "0", "--quiet"),
             "read-only filesystem")
