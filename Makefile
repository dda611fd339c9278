# Every target sets itself up on a fresh machine: it creates .venv and installs what it needs.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test lint demo bench clean

# setup.py and the C++ kernels too: an editable install compiles the extension only when it runs.
$(STAMP): pyproject.toml setup.py worker/_pybuffer.h worker/splat/_parallel.h worker/splat/_binning.h \
		worker/splat/_composite.cpp worker/splat/_project.cpp worker/localize/_nearest.cpp
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# torch first and pinned: the CPU build lies on this machine's disk, an unpinned one pulls CUDA.
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .

demo: $(STAMP)
	$(BIN)/geoloc demo

# Heavy measurements (tens of minutes on 2 cores); each script also runs on its own with --help.
bench: $(STAMP)
	$(BIN)/python bench/raster.py
	$(BIN)/python bench/train.py
	$(BIN)/python bench/train_kernels.py --layers workqueue tbb
	$(BIN)/python bench/reconstruct.py
	$(BIN)/python bench/descriptors.py
	$(BIN)/python bench/gallery.py throughput
	$(BIN)/python bench/gallery.py search
	$(BIN)/python bench/localize.py --preset cpu
	$(BIN)/python bench/query_time.py --out bench/out/query_time
	$(BIN)/python bench/localize.py --preset paper
	$(BIN)/python bench/modes.py --out bench/out/modes --splat-iterations 400 --splat-max-gaussians 300000 --min-inliers 50 15
	$(BIN)/python bench/service.py
	$(BIN)/python bench/fuzz_inputs.py
	$(BIN)/python bench/evaluate_throughput.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
