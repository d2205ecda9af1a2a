# The two commands of the set-up: `make demo` and `make test`. Each installs what it needs.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test install lint protos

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

protos: $(STAMP)
	PYTHON=$(PY) scripts/gen_protos.sh
