"""Fuzz the Alembic (alembic3d) reader: `make fuzz FUZZ_TARGETS=abc`
(or `.venv/bin/python fuzz/fuzz_abc.py CORPUS_DIR -max_total_time=600`). A crash of the native
library itself ends the fuzzer; in a run the per-asset guard turns it into that asset's failure."""

from _common import run_reader

if __name__ == "__main__":
    run_reader("abc", "abc", ("*.abc", "abc/*"))
