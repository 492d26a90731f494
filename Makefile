# Everything runs from a project-local virtual environment that the first target creates.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= out
WORKERS ?= 1

.PHONY: help setup dataset dataset-ycbv test test-fast bench bench-learning demo validate preview clean

help:
	@echo "make dataset       render the embedded-default dataset into $(OUT)/dataset (validated, with previews)"
	@echo "make test          run the test suite (real Blender renders, CPU)"
	@echo "make dataset-ycbv  YCB-Video-aligned shards (YCBV_ROOT=..., default: a small fixture it writes)"
	@echo "make demo          dataset -> training -> tabletop sequence -> prediction -> fusion report"
	@echo "make bench         benchmarks; figures go to BENCHMARKS.md"
	@echo "make bench-learning  render a synthetic set, train DS and RGB-D on the CPU, Table 1 + fusion (long)"
	@echo "make setup         only create $(VENV)"

$(STAMP): pyproject.toml
	@bash scripts/system-deps.sh
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[train,dev,bench]'
	@touch $(STAMP)

setup: $(STAMP)

dataset: $(STAMP)
	$(BIN)/xsection dataset --config configs/default.yaml --out $(OUT)/dataset --workers $(WORKERS) --preview
	$(BIN)/xsection validate $(OUT)/dataset

YCBV_ROOT ?=
dataset-ycbv: $(STAMP)
	$(BIN)/xsection dataset-ycbv $(if $(YCBV_ROOT),--root $(YCBV_ROOT),--fixture $(OUT)/ycbv-fixture) --out $(OUT)/dataset-ycbv --preview
	$(BIN)/xsection validate $(OUT)/dataset-ycbv

test: $(STAMP)
	$(BIN)/pytest -q

test-fast: $(STAMP)
	$(BIN)/pytest -q -m "not slow"

demo: $(STAMP)
	$(BIN)/xsection demo --out $(OUT)/demo

bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

# Not part of `make bench`: it renders a dataset and trains several networks (about an hour or more on 2 cores).
bench-learning: $(STAMP)
	$(BIN)/python benchmarks/bench_learning.py --data $(OUT)/learn-data --tabletop $(OUT)/learn-tabletop --out $(OUT)/bench-learning

clean:
	rm -rf $(OUT)
