# Everything a fresh machine needs: `make shards` and `make test` build the venv themselves.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
OUT    ?= out/sample
STAMP  := $(VENV)/.installed

.PHONY: shards test test-slow test-all bench clean venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[torch,test]'
	touch $(STAMP)

## run the main job on the bundled sample corpus
shards: $(STAMP)
	$(BIN)/lato shards manifests/sample_corpus.jsonl --out $(OUT) --max-failed 3

## the test suite (slow tests excluded; see README)
test: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

test-all: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python bench/bench_process.py

clean:
	rm -rf out .pytest_cache
