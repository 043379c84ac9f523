# Two commands on a fresh machine (see README.md):
#   make demo   synthesize a small WOD-format dataset and run the pipeline on it
#   make test   lint (ruff) and the whole test suite, conformance tests against the official WOD code included
# Each target creates / updates the virtualenvs it needs.

PYTHON ?= python3
VENV := .venv
REF := .venv-wod
# The CPU wheel of torch these machines install locally; on a GPU machine install a
# CUDA build of torch first (README, "GPU install") and `make` leaves it alone.
TORCH_SPEC ?= torch==2.13.0
SPCONV_EXTRA ?= cpu
DEMO ?= data/demo
TEST_WORKERS ?= 2

.PHONY: demo test reference-env venv bench-prepare bench-eval clean-demo

$(VENV)/.installed: pyproject.toml
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -c "import torch" 2>/dev/null || $(VENV)/bin/pip install -q "$(TORCH_SPEC)"
	$(VENV)/bin/pip install -q -e ".[$(SPCONV_EXTRA),dev]"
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

bench-eval: $(VENV)/.installed $(REF)/.installed
	$(VENV)/bin/python benchmarks/eval.py --frames 10000

bench-prepare: $(VENV)/.installed $(REF)/.installed
	$(VENV)/bin/python benchmarks/prepare.py

clean-demo:
	rm -rf $(DEMO)
