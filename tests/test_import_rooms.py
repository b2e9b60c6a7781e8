"""The read side stays light: importing format, geometry and eval loads none of the preprocessing stack.

Each check runs in a fresh interpreter (``sys.modules`` of this test process is polluted by others).
"""

import json
import pkgutil
import subprocess
import sys

import pytest

from conftest import REPO

HEAVY = ("dask", "distributed", "pymeshlab", "manifold3d", "trimesh")
LIGHT_PACKAGES = ("pipeline.format", "pipeline.geometry", "pipeline.eval")


def _modules_of(package: str) -> list[str]:
    """The package and every module in it, found on disk (a new module is checked without listing it)."""
    path = REPO / package.replace(".", "/")
    return [package] + [f"{package}.{m.name}" for m in pkgutil.iter_modules([str(path)])]


def _heavy_loaded_by(module: str) -> list[str]:
    code = (
        "import importlib, json, sys\n"
        f"importlib.import_module({module!r})\n"
        f"heavy = {HEAVY!r}\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in heavy)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, f"importing {module} failed:\n{out.stderr}"
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("module", [m for p in LIGHT_PACKAGES for m in _modules_of(p)])
def test_read_side_imports_no_preprocessing_stack(module):
    assert _heavy_loaded_by(module) == []


def test_the_check_sees_a_heavy_import():
    # the same probe must report a heavy import when there is one (else the test above proves nothing);
    # the preprocessing rooms import these lazily, so probe the library itself
    assert "trimesh" in _heavy_loaded_by("trimesh")


# pipeline.run.executors: the generic executors (in this process, Dask, no stage code): `lato encode`
# runs its pieces on them as `lato shards` runs its tasks
READ_SIDE = ("pipeline._cache", "pipeline.errors", "pipeline.format", "pipeline.geometry", "pipeline.eval",
             "pipeline.loader", "pipeline.run.executors")


def _pipeline_imports(path) -> set[str]:
    """Every ``pipeline.*`` module a source file imports, at the top or inside a function."""
    import ast

    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return {n for n in names if n == "pipeline" or n.startswith("pipeline.")}


def _is_read_side(module: str) -> bool:
    return any(module == room or module.startswith(room + ".") for room in READ_SIDE)


def test_lato_model_imports_only_the_read_side_of_pipeline():
    # every import statement, lazy ones inside functions included
    found = {f"{p.relative_to(REPO)}: {m}" for p in (REPO / "lato_model").rglob("*.py")
             for m in _pipeline_imports(p) if not _is_read_side(m)}
    assert not found, f"lato_model imports the preprocessing side of pipeline: {sorted(found)}"
    # and what importing every module loads, in a fresh interpreter
    code = (
        "import importlib, json, pkgutil, sys\n"
        "import lato_model\n"
        "for m in pkgutil.walk_packages(lato_model.__path__, 'lato_model.'):\n"
        "    importlib.import_module(m.name)\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.startswith('pipeline.') or m.split('.')[0] in "
        f"{HEAVY!r})))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    loaded = json.loads(out.stdout.strip().splitlines()[-1])
    assert [m for m in loaded if not _is_read_side(m)] == []


def test_the_room_check_sees_a_preprocessing_import(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from pipeline.run.runner import run\n    import pipeline.io.load\n")
    assert {m for m in _pipeline_imports(bad) if not _is_read_side(m)} == {"pipeline.run.runner", "pipeline.io.load"}
