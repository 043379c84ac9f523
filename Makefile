# Two commands on a fresh machine (see README.md):
#   make demo   synthesize a small WOD-format dataset and run the pipeline on it
#   make test   lint (ruff) and the whole test suite, conformance tests against the official WOD code included
# Each target creates / updates the virtualenvs it needs.

PYTHON ?= python3
VENV := .venv
REF := .venv-wod
# The CPU wheel of torch these machines install locally; on a GPU machine install a
# CUDA build of torch first (docs/install.md, "GPU install") and `make` leaves it alone.
TORCH_SPEC ?= torch==2.13.0
SPCONV_EXTRA ?= cpu
# Triton, installed only where torch did not bring it (torch's CPU wheel): spconv-triton imports it, and
# the layout tests build models under spconv-triton on the CPU (its kernels, which need a GPU, never run
# there). Never over a CUDA or ROCm torch: theirs is the Triton matched to them.
TRITON_SPEC ?= triton==3.9.0
DEMO ?= data/demo
TEST_WORKERS ?= 2

.PHONY: demo test test-pythons reference-env venv bench-prepare bench-eval clean-demo

$(VENV)/.installed: pyproject.toml conquer/wod/_point_kernel.c conquer/wod/_objects_kernel.c conquer/ops/_overlap_kernel.c \
		conquer/eval/_crowd_kernel.c conquer/ops/_buffers.h
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -c "import torch" 2>/dev/null || $(VENV)/bin/pip install -q "$(TORCH_SPEC)"
	$(VENV)/bin/pip install -q -e ".[$(SPCONV_EXTRA),triton,dev]"
	$(VENV)/bin/python -c "import triton" 2>/dev/null || $(VENV)/bin/pip install -q "$(TRITON_SPEC)"
	touch $@

venv: $(VENV)/.installed

# The official waymo-open-dataset package (TensorFlow 2.13, numpy 1.23) cannot live in
# the main environment; conformance tests and benchmarks call it through a subprocess.
$(REF)/.installed:
	test -x $(REF)/bin/python || $(PYTHON) -m venv $(REF)
	$(REF)/bin/pip install -q waymo-open-dataset-tf-2-12-0==1.6.7
	touch $@

reference-env: $(REF)/.installed

demo: $(VENV)/.installed
	$(VENV)/bin/conquer run pipelines/demo.toml

test: $(VENV)/.installed $(REF)/.installed
	$(VENV)/bin/ruff check .
	$(VENV)/bin/python -m pytest -n $(TEST_WORKERS) --durations=15

# The other Pythons of requires-python, checked without torch / spconv: only torch's CPU wheel
# for 3.11 lies on these machines' disks, the others would be multi-GB CUDA downloads. Each gets
# .venv-pyXY (git-ignored by a .gitignore of its own) with conquer (--no-deps) and its
# dependencies less torch, read from the installed metadata (not restated here), then imports,
# every command's --help, and the tests that need no torch (TORCHLESS_TESTS). The training path
# is tested on 3.11 only (`make test`).
OTHER_PYTHONS ?= 3.10 3.12 3.13
# Set (CI does) to remove each .venv-pyXY once checked: ~0.5 GB each, on a disk the suite shares.
DROP_PYTHON_ENVS ?=
# Whole files that import no torch, at import time or in any test (the rest of tests/eval runs
# NMS or the model, which are torch's).
TORCHLESS_TESTS ?= tests/test_config.py tests/wod tests/synth tests/data/test_prepare.py tests/data/test_prepare_v2.py \
	tests/report/test_collect.py \
	tests/eval/test_export.py tests/eval/test_selection.py tests/eval/test_wod_metrics.py \
	tests/cli/test_pipeline_values.py tests/test_shared_definitions.py
# The dependencies of the installed conquer to install by hand: every one but torch, and of the
# extras only pytest (of dev).
define TORCHLESS_DEPS
import importlib.metadata as m, re
for r in m.requires("conquer"):
    spec, _, marker = r.partition(";")
    name = re.match(r"[A-Za-z0-9._-]+", spec).group().lower()
    if name != "torch" and ("extra" not in marker or name == "pytest"):
        print(spec.strip() if "extra" in marker else r)
endef
export TORCHLESS_DEPS
# The interpreter for Python X.Y: pythonX.Y when it runs, else the newest pyenv install of X.Y.
find_python = $$(python$(1) -c '' 2>/dev/null && command -v python$(1) || \
	ls -d $$(pyenv root 2>/dev/null)/versions/$(1).*/bin/python$(1) 2>/dev/null | sort -V | tail -1)

test-pythons:
	@fail=; for v in $(OTHER_PYTHONS); do \
	  start=$$(date +%s); py=$(call find_python,$$v); env=.venv-py$$(echo $$v | tr -d .); \
	  echo "== Python $$v ($${py:-not found}) in $$env, without torch"; \
	  if test -n "$$py" && ( set -e; \
	    test -x $$env/bin/python || $$py -m venv $$env; \
	    echo '*' > $$env/.gitignore; \
	    $$env/bin/pip install -qq --no-deps -e .; \
	    $$env/bin/python -c "$$TORCHLESS_DEPS" > $$env/requirements.txt; \
	    $$env/bin/pip install -qq --no-warn-conflicts -r $$env/requirements.txt; \
	    $$env/bin/python -c "import conquer, conquer_cli"; \
	    $$env/bin/conquer --help > /dev/null; \
	    for c in $$($$env/bin/python -c "import typer; from conquer_cli.app import app; \
	        print(*typer.main.get_command(app).commands)"); do \
	      $$env/bin/conquer $$c --help > /dev/null || { echo "conquer $$c --help failed"; exit 1; }; done; \
	    $$env/bin/conquer configs > /dev/null; \
	    OMP_NUM_THREADS=1 $$env/bin/python -m pytest -q -p no:cacheprovider $(TORCHLESS_TESTS) ); \
	  then result=ok; else result=FAILED; fail="$$fail $$v"; fi; \
	  if test -n "$(DROP_PYTHON_ENVS)"; then rm -rf $$env; fi; \
	  echo "== Python $$v: $$result, $$(( $$(date +%s) - start )) s"; \
	done; \
	test -z "$$fail" || { echo "test-pythons: failed on$$fail"; exit 1; }

bench-eval: $(VENV)/.installed $(REF)/.installed
	$(VENV)/bin/python benchmarks/eval.py --frames 10000

bench-prepare: $(VENV)/.installed $(REF)/.installed
	$(VENV)/bin/python benchmarks/prepare.py

clean-demo:
	rm -rf $(DEMO)
