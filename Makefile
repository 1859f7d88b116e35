# Two entry points: `make demo` (set up, prepare a small sample) and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN = $(VENV)/bin

.PHONY: demo test lint clean

PLUGINS = plugins/granular-proportional plugins/granular-strainrate

$(BIN)/granular: pyproject.toml $(addsuffix /pyproject.toml,$(PLUGINS))
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]' $(addprefix -e ,$(PLUGINS))
	touch $@

demo: $(BIN)/granular
	mkdir -p demo
	$(BIN)/granular prepare --n 256 --seed 0 -o demo/sample.h5
	$(BIN)/granular run demo/sample.h5 --driver gqsm --q-max 0.2 --dq 0.001 -o demo/run.h5 --force

test: $(BIN)/granular
	$(BIN)/ruff check granular tests benchmarks examples plugins mkdocs_hooks.py
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) demo
