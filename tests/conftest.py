import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLE_CORPUS = REPO / "manifests" / "sample_corpus"
SAMPLE_MANIFEST = REPO / "manifests" / "sample_corpus.jsonl"
# small real meshes for the default tests (licences in tests/data/LICENSES.tsv); the bundled sample
# corpus (manifests/sample_corpus/, licences in its LICENSES.tsv) serves the tests too
TEST_DATA = REPO / "tests" / "data"
SHARED_CORPUS = Path(os.environ.get("LATO_SHARED_CORPUS", REPO.parent / "shared" / "corpus"))
# set (e.g. by .ci/run) where the shared corpus must be present: its tests then fail instead of skipping
REQUIRE_CORPUS = os.environ.get("LATO_REQUIRE_CORPUS", "") not in ("", "0")

# fixture modules, available to every test without importing them (``tests`` is on the path: pyproject.toml)
pytest_plugins = ["loader.loader_fixtures", "s3_fixtures"]


def _corpus_missing() -> str:
    return (f"needs the shared corpus of real meshes, not found at {SHARED_CORPUS} "
            "(lay ../shared beside the clone or set LATO_SHARED_CORPUS)")


def pytest_collection_modifyitems(config, items):
    """Tests that use the ``corpus`` fixture carry the ``corpus`` marker (so ``-m "not corpus"`` works)."""
    for item in items:
        if "corpus" in getattr(item, "fixturenames", ()) and not item.get_closest_marker("corpus"):
            item.add_marker(pytest.mark.corpus)


def pytest_runtest_setup(item):
    """A ``corpus`` test skips, with the reason printed, when the shared corpus is absent; under
    LATO_REQUIRE_CORPUS=1 it fails instead (CI sets it, so a missing corpus cannot hide as skips)."""
    if item.get_closest_marker("corpus") and not SHARED_CORPUS.is_dir():
        if REQUIRE_CORPUS:
            pytest.fail(_corpus_missing() + "; LATO_REQUIRE_CORPUS is set", pytrace=False)
        pytest.skip(_corpus_missing())


@pytest.fixture(scope="session")
def corpus() -> Path:
    """The shared corpus of real meshes (CI lays ../shared beside the clone); marks the test ``corpus``."""
    if not SHARED_CORPUS.is_dir():  # reached only if the marker hook above did not run
        pytest.skip(_corpus_missing())
    return SHARED_CORPUS


def write_obj(path, vertices, faces):
    with open(path, "w") as fh:
        for v in vertices:
            fh.write("v " + " ".join(repr(float(x)) for x in v) + "\n")
        for f in faces:
            fh.write("f " + " ".join(str(int(i) + 1) for i in f) + "\n")
    return str(path)


def write_off(path, vertices, faces):
    with open(path, "w") as fh:
        fh.write(f"OFF\n{len(vertices)} {len(faces)} 0\n")
        for v in vertices:
            fh.write(" ".join(repr(float(x)) for x in v) + "\n")
        for f in faces:
            fh.write("3 " + " ".join(str(int(i)) for i in f) + "\n")
    return str(path)


def tetrahedron():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return v, f


def load_normalized(path):
    """(vertices (N,3) float32 centred, max extent 1; faces (M,3) int64) via trimesh (duplicates welded)."""
    import trimesh

    m = trimesh.load(path, force="mesh")
    v = np.asarray(m.vertices, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    v = ((v - (lo + hi) / 2) / (hi - lo).max()).astype(np.float32)
    return np.ascontiguousarray(v), np.ascontiguousarray(m.faces, dtype=np.int64)


def kill_process_groups(procs) -> None:
    """SIGKILL the process group of each of ``procs`` (started with ``start_new_session``), last first."""
    import signal

    for p in procs[::-1]:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


@pytest.fixture(autouse=True)
def _fresh_guard_children():
    """Each test's guarded calls run in children forked from the process as the test left it (its
    monkeypatches, its environment), not in long-lived children forked for an earlier test."""
    from pipeline.run.guard import retire_children

    retire_children()
    yield
    retire_children()
