"""Fuzz the FBX (ufbx, in its own child process) reader: `make fuzz FUZZ_TARGETS=fbx`
(or `.venv/bin/python fuzz/fuzz_fbx.py CORPUS_DIR -max_total_time=600`). A crash of the native
library itself ends the fuzzer; in a run the per-asset guard turns it into that asset's failure."""

from _common import run_reader

if __name__ == "__main__":
    run_reader("fbx", "fbx", ("*.fbx", "fbx/*"))
