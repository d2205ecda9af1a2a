# The two commands of the set-up: `make demo` and `make test`. Each installs what it needs.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test install lint typecheck bench protos

$(STAMP): pyproject.toml clients/python/pyproject.toml scripts/install.sh
	VENV=$(VENV) scripts/install.sh

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m soar.demo

test: $(STAMP)
	$(PY) -m pytest

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# mypy on the light packages (soar_service, soar_client, soar.geometry, soar.pose): pyproject.toml
typecheck: $(STAMP)
	$(VENV)/bin/mypy

# The benchmarks in bench/, each with its docstring's first line and how long it takes.
bench:
	@python3 scripts/list_bench.py bench

protos: $(STAMP)
	PYTHON=$(PY) scripts/gen_protos.sh
