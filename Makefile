# The two commands of the set-up: `make demo` and `make test`. Each installs what it needs.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast test-narrow install lint typecheck bench protos

$(STAMP): pyproject.toml clients/python/pyproject.toml scripts/install.sh
	VENV=$(VENV) scripts/install.sh

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m soar.demo

test: $(STAMP)
	$(PY) -m pytest

# The tests without those marked slow (map builds, training runs): seconds, for the edit loop.
test-fast: $(STAMP)
	$(PY) -m pytest -m "not slow"

# The float-sensitive tests again with numpy's SIMD dispatch narrowed to its baseline and
# OpenBLAS on its oldest x86-64 kernel (present on every x86-64 CPU; never a newer one the
# CPU may lack): another summation order, so an exact float comparison fails here first.
NARROW_ENV = NPY_DISABLE_CPU_FEATURES="$$($(PY) scripts/narrow_simd.py)" \
	$$([ "$$(uname -m)" = x86_64 ] && echo OPENBLAS_CORETYPE=Prescott)
test-narrow: $(STAMP)
	env $(NARROW_ENV) $(PY) -m pytest tests/pose tests/geometry tests/test_metrics.py tests/test_evaluate.py

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# mypy on the light packages and the route (soar_service, soar_client, soar.geometry, soar.pose,
# pipeline, mappkg, package, scan, evaluate, cellmap): pyproject.toml
typecheck: $(STAMP)
	$(VENV)/bin/mypy

# The benchmarks in bench/, each with its docstring's first line and how long it takes.
bench:
	@python3 scripts/list_bench.py bench

protos: $(STAMP)
	PYTHON=$(PY) scripts/gen_protos.sh
