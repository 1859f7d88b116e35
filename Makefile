# Two entry points: `make demo` (set up, run `granular reproduce --preset quick` into demo/)
# and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN = $(VENV)/bin

.PHONY: demo test lint clean

PLUGINS = plugins/granular-proportional plugins/granular-strainrate

$(BIN)/granular: pyproject.toml $(addsuffix /pyproject.toml,$(PLUGINS))
	@echo "setting up $(VENV): granular, its test extra and the plugins (a few minutes the first time)"
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -qq --upgrade pip
	$(BIN)/python -m pip install -qq -e '.[test]' $(addprefix -e ,$(PLUGINS))
	touch $@

demo: $(BIN)/granular
	$(BIN)/granular reproduce --preset quick --out demo

test: $(BIN)/granular
	$(BIN)/ruff check granular tests benchmarks examples plugins mkdocs_hooks.py
	$(BIN)/python -m pytest -q

# The style check and the import contract of pyproject.toml, without the tests (pytest
# checks the contract too: tests/test_layers.py).
lint: $(BIN)/granular
	$(BIN)/ruff check granular tests benchmarks examples plugins mkdocs_hooks.py
	$(BIN)/lint-imports --no-cache

clean:
	rm -rf $(VENV) demo
