# Everything runs from a project-local virtual environment that the first target creates.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= out
DATASET ?= $(OUT)/dataset
# One Blender process with every core as Cycles threads renders more crops/s than one process per core
# (BENCHMARKS.md: processes against threads); WORKERS=N runs N processes.
WORKERS ?= 1

.PHONY: help setup dataset scenes dataset-clutter dataset-ycbv lint test test-fast mutation-check bench bench-learning bench-fusion-layers bench-clutter-training demo validate preview addon gpu-check clean

help:
	@echo "make dataset       render the embedded-default dataset into $(OUT)/dataset (validated, with previews)"
	@echo "make validate      check every shard of $(DATASET) against the spec (DATASET=... or OUT=...)"
	@echo "make preview       contact sheet, statistics and per-sample views of $(DATASET)"
	@echo "make test          run the test suite (real Blender renders, CPU)"
	@echo "make test-fast     the tests that need neither Blender renders nor training (under 2 minutes)"
	@echo "make lint          ruff: pyflakes, import order, docstrings (config in pyproject.toml)"
	@echo "make mutation-check plant known bugs one at a time; every one must make its tests fail"
	@echo "make dataset-ycbv  YCB-Video-aligned shards (YCBV_ROOT=..., default: a small fixture it writes)"
	@echo "make demo          dataset -> training -> tabletop sequence -> prediction -> fusion report"
	@echo "make bench         benchmarks; figures go to BENCHMARKS.md"
	@echo "make addon         the Blender extension zip of the GUI panel in $(OUT)/addon (built and validated)"
	@echo "make bench-learning  render a synthetic set, train DS and RGB-D on the CPU, Table 1 + fusion (long)"
	@echo "make bench-fusion-layers  cluttered tabletop with a mug and a bowl: DF, first-layer and L-layer fusion"
	@echo "make scenes        BOP scenes of the embedded default (configs/scenes.yaml) into $(OUT)/scenes"
	@echo "make dataset-clutter  the embedded default with distractors (configs/clutter.yaml) into $(OUT)/dataset-clutter"
	@echo "make bench-clutter-training  train with visible vs amodal silhouettes, evaluate on held-out cluttered crops (long)"
	@echo "make gpu-check     one GPU: Cycles OptiX/CUDA vs CPU, training steps/s, learning, fusion (< 8 min; ARGS=--dry-run)"
	@echo "make setup         only create $(VENV)"

$(STAMP): pyproject.toml
	@bash scripts/system-deps.sh
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[train,dev,bench,recordings]'
	@touch $(STAMP)

setup: $(STAMP)

dataset: $(STAMP)
	$(BIN)/xsection dataset --config configs/default.yaml --out $(OUT)/dataset --workers $(WORKERS) --preview
	$(BIN)/xsection validate $(OUT)/dataset

dataset-clutter: $(STAMP)
	$(BIN)/xsection dataset --config configs/clutter.yaml --out $(OUT)/dataset-clutter --workers $(WORKERS) --preview
	$(BIN)/xsection validate $(OUT)/dataset-clutter

scenes: $(STAMP)
	$(BIN)/xsection scenes --config configs/scenes.yaml --out $(OUT)/scenes --workers $(WORKERS) --preview
	$(BIN)/xsection validate $(OUT)/scenes

YCBV_ROOT ?=
dataset-ycbv: $(STAMP)
	$(BIN)/xsection dataset-ycbv $(if $(YCBV_ROOT),--root $(YCBV_ROOT),--fixture $(OUT)/ycbv-fixture) --out $(OUT)/dataset-ycbv --preview
	$(BIN)/xsection validate $(OUT)/dataset-ycbv

lint: $(STAMP)
	$(BIN)/ruff check .

test: $(STAMP)
	$(BIN)/pytest -q

# Everything but Blender renders, training runs and the slow tests (markers: pyproject.toml, set by tests/conftest.py):
# 1.5-2 minutes on 2 cores. -q ends with the count of tests run.
test-fast: $(STAMP)
	$(BIN)/pytest -q -m "not slow and not blender and not train"

# Not part of CI (minutes per mutation); run it before calling a change to a tested module done.
mutation-check: $(STAMP)
	$(BIN)/python scripts/mutation-check

demo: $(STAMP)
	$(BIN)/xsection demo --out $(OUT)/demo

bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

validate: $(STAMP)
	$(BIN)/xsection validate $(DATASET)

preview: $(STAMP)
	$(BIN)/xsection preview $(DATASET)
	$(BIN)/xsection view $(DATASET) --count 4

addon: $(STAMP)
	$(BIN)/python scripts/build_addon.py $(OUT)/addon

# Not part of `make bench`: it renders a dataset and trains several networks (about an hour or more on 2 cores).
bench-learning: $(STAMP)
	$(BIN)/python benchmarks/bench_learning.py --data $(OUT)/learn-data --tabletop $(OUT)/learn-tabletop --out $(OUT)/bench-learning

# A few minutes on 2 cores: renders a 24-frame 320x240 orbit with layers: 4 and fuses it 5 ways under 2 rules.
bench-fusion-layers: $(STAMP)
	$(BIN)/python benchmarks/bench_fusion_layers.py --out $(OUT)/bench-fusion-layers

# Not part of `make bench`: renders a cluttered set and trains two networks (about an hour or more on 2 cores).
bench-clutter-training: $(STAMP)
	$(BIN)/python benchmarks/bench_clutter_training.py --out $(OUT)/bench-clutter-training

# One results file for one GPU machine (out/gpu-check/results.json, results.md), under 8 minutes; ARGS=--dry-run
# runs the same steps at toy size on the CPU (under 3 minutes on 2 cores), ARGS="--budget-s S" bounds the wall time.
ARGS ?=
gpu-check: $(STAMP)
	$(BIN)/python scripts/gpu-check $(ARGS)

clean:
	rm -rf $(OUT)
