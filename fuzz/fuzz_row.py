"""Fuzz the shard-row decoder: a valid row with fuzzed counts and blobs must decode or raise
CorruptRow (a ValueError naming the column), never crash a kernel.

    make fuzz FUZZ_TARGETS=row FUZZ_SECONDS=600
"""

import os
import sys

import atheris

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

import pipeline.geometry.labels  # noqa: E402,F401 - numba kernels: compiled from uninstrumented bytecode
import pipeline.geometry.mesh  # noqa: E402,F401
import pipeline.geometry.vdf  # noqa: E402,F401

with atheris.instrument_imports(include=["pipeline.format"]):
    from pipeline.format import codec  # noqa: E402
    from pipeline.format.rowcheck import CorruptRow  # noqa: E402
from pipeline.run.sample import SampleConfig, sample_row  # noqa: E402

_V = np.array([[-0.5, -0.5, -0.5], [0.5, -0.5, -0.5], [-0.5, 0.5, -0.5], [-0.5, -0.5, 0.5]], np.float32)
_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int32)
BASE = sample_row("fuzz", _V, _F, [0, 0, 0], 1.0,
                  SampleConfig(n_points=64, edge_fraction=0.25, edge_voxels=True, base_resolution=8, levels=1))
BLOBS = [k for k, v in BASE.items() if isinstance(v, bytes)]
INTS = [k for k, v in BASE.items() if isinstance(v, int) and not isinstance(v, bool)]


def one(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    row = dict(BASE)
    for _ in range(fdp.ConsumeIntInRange(1, 4)):
        if fdp.ConsumeBool():
            key = BLOBS[fdp.ConsumeIntInRange(0, len(BLOBS) - 1)]
            blob = bytearray(row[key])
            if blob and fdp.ConsumeBool():
                i = fdp.ConsumeIntInRange(0, len(blob) - 1)
                blob[i] = fdp.ConsumeIntInRange(0, 255)
            else:
                blob = bytearray(fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 256)))
            row[key] = bytes(blob)
        else:
            key = INTS[fdp.ConsumeIntInRange(0, len(INTS) - 1)]
            row[key] = fdp.ConsumeIntInRange(-2, 1 << 20)
    try:
        codec.decode_row(row)
    except CorruptRow:
        pass


if __name__ == "__main__":
    atheris.Setup(sys.argv, one)
    atheris.Fuzz()
