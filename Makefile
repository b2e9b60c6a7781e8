# Everything a fresh machine needs: `make shards` and `make test` build the venv themselves.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
OUT    ?= out/sample
STAMP  := $(VENV)/.installed

.PHONY: shards test test-slow test-all bench clean venv fuzz browser report lint docs docs-gen docs-serve blender

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[torch,test]'
	$(BIN)/python -m pipeline.run.warmup  # numba kernels into the per-version cache (docs/cluster.md)
	touch $(STAMP)

## run the main job on the bundled sample corpus
shards: $(STAMP)
	$(BIN)/lato shards manifests/sample_corpus.jsonl --out $(OUT) --max-failed 3

## the test suite (slow tests excluded; docs/testing.md)
test: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

## pyflakes, pycodestyle and import order (ruff, configured in pyproject.toml)
lint: $(STAMP)
	@$(BIN)/ruff --version 2>/dev/null | grep -q '0.17.7' || $(BIN)/pip install --quiet -e '.[lint]'
	$(BIN)/ruff check .

## the documentation site (MkDocs + Material, mkdocs.yml) into site/; --strict: a broken link, an unknown
## anchor or a page left out of the nav fails the build. The `docs` extra is installed when missing.
DOCS_CHECK := $(BIN)/python -c "import mkdocs, material, mkdocstrings_handlers.python" 2>/dev/null
docs: docs-gen
	@$(DOCS_CHECK) || $(BIN)/pip install --quiet -e '.[docs]'
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --site-dir site

## rewrite the generated pages (docs/commands.md from the parsers, docs/format.md from the schema)
docs-gen: $(STAMP)
	$(BIN)/python -m tools.gen_docs

docs-serve: docs-gen
	@$(DOCS_CHECK) || $(BIN)/pip install --quiet -e '.[docs]'
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs serve

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

test-all: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python bench/bench_process.py

## the curation report of the sample run ($(OUT)/report.html; `make shards` first)
report: $(STAMP)
	$(BIN)/lato report $(OUT) --out $(OUT)/report.html

## headless Chromium + its driver for the report's browser test, from Debian's packages (no browser download)
browser:
	@if command -v chromium >/dev/null && command -v chromedriver >/dev/null; then echo "chromium: installed"; else \
		SUDO=$$([ "$$(id -u)" = 0 ] || echo sudo); \
		$$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends \
			chromium chromium-driver; fi

## Blender as a Python module (bpy 4.5 LTS: GPL, about 800 MB, needs Python 3.11 and its own numpy<2) in its
## own venv, never the project's: .blend files and the Blender fallback use it through LATO_BLENDER
BLENDER_PYTHON ?= $(PYTHON)
BLENDER_VENV   ?= .venv-blender
BLENDER_STAMP  := $(BLENDER_VENV)/.installed-bat-1.23
blender: $(BLENDER_STAMP)
	@echo "Blender is ready; point the pipeline to it with:"
	@echo "  export LATO_BLENDER=$(abspath $(BLENDER_VENV))/bin/python"

$(BLENDER_STAMP):
	$(BLENDER_PYTHON) -m venv $(BLENDER_VENV)
	$(BLENDER_VENV)/bin/pip install --quiet --upgrade pip
	$(BLENDER_VENV)/bin/pip install --quiet 'bpy==4.5.*'
	$(BLENDER_VENV)/bin/pip install --quiet --no-deps 'blender-asset-tracer==1.23'
	$(BLENDER_VENV)/bin/python -c "import bpy, blender_asset_tracer as bat; \
		print('bpy', bpy.app.version_string, '+ blender-asset-tracer', bat.__version__)"
	touch $(BLENDER_STAMP)

clean:
	rm -rf out .pytest_cache

## coverage-guided fuzzing of every reader and the row decoder (atheris; the `fuzz` extra), FUZZ_SECONDS each
FUZZ_SECONDS ?= 60
FUZZ_TARGETS ?= glb gltf obj ply stl off row objaverse fbx dae usd abc
fuzz:
	@test -x $(BIN)/python || $(MAKE) venv
	@$(BIN)/python -c "import atheris" 2>/dev/null || $(BIN)/pip install --quiet 'atheris>=2.3'  # the fuzz extra
	@mkdir -p out/fuzz
	@for t in $(FUZZ_TARGETS); do \
		echo "== fuzz $$t ($(FUZZ_SECONDS) s)"; \
		mkdir -p out/fuzz/$$t/corpus out/fuzz/$$t/crashes; \
		nice -n 19 $(BIN)/python fuzz/fuzz_$$t.py out/fuzz/$$t/corpus -max_total_time=$(FUZZ_SECONDS) \
			-max_len=4096 -rss_limit_mb=2048 -timeout=300 -artifact_prefix=out/fuzz/$$t/crashes/ -print_final_stats=1 \
			2>&1 | tee out/fuzz/$$t/log.txt | grep -E "^(==|#[0-9]+[[:space:]]+DONE|stat::number_of_executed_units|.*ERROR)" ; \
	done
