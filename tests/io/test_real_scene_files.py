"""Real scene files written by other exporters than the Blender that wrote the test scene (SketchUp,
MeshLab, Blender 2.49's Illusoft Collada 1.4.0 exporter, Blender 2.8x/2.9x, Blender 5.0's USD
exporter; sources and licences in ``tests/data/LICENSES.tsv``), each read to the triangles and the
bounding box (metres, +Y up) that Blender 4.5's own importers give for it (``bench/bench_readers.py``
compares the two readers on any folder); a USDC whose ``metersPerUnit`` is stored as a float is in
``test_formats_usd.py``."""

import numpy as np
import pytest

from conftest import TEST_DATA
from pipeline.io.load import load_asset
from scenes import MAX_BYTES, normalized

REAL = TEST_DATA / "scenes" / "real"

# file, triangles, bounding box min, max (Blender 4.5's importers give the same; for the SketchUp file
# Blender keeps the inches and sets the scene's unit scale to 0.0254, which is the same box in metres)
CASES = [
    ("sketchup15_cone.dae", 38, (-0.075, 0.0, -0.075), (0.075, 0.17, 0.075)),
    ("meshlab_tiago_wrist.dae", 90, (-0.04167, -0.04167, -0.02229), (0.04733, 0.04167, 0.02229)),
    ("blender249_illusoft_romeo_wrist.dae", 264, (-0.02106, -0.02106, -0.02106), (0.02106, 0.02106, 0.02106)),
    ("blender281_anymal_battery.dae", 12, (-0.22588, -0.07014, -0.0625), (0.23221, 0.00396, 0.0625)),
    ("blender293_puma560_collision4.dae", 94, (-0.127, -0.0762, -0.08614), (0.35179, 0.0, 0.08614)),
    ("blender500_ngon.usda", 13, (-3.80207, 0.0, -1.0), (4.00694, 0.0, 1.0)),
]


@pytest.mark.parametrize("name, n_triangles, low, high", CASES, ids=[c[0] for c in CASES])
def test_a_real_file_reads_as_blenders_importer_reads_it(name, n_triangles, low, high):
    raw = load_asset(str(REAL / name), max_bytes=MAX_BYTES)
    assert len(raw.faces) == n_triangles
    np.testing.assert_allclose(raw.vertices.min(0), low, atol=2e-5)
    np.testing.assert_allclose(raw.vertices.max(0), high, atol=2e-5)
    _, mesh = normalized(str(REAL / name))
    assert len(mesh.faces) > 0
