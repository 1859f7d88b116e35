# Entry points: `make demo` (set up, run `granular reproduce --preset quick` into demo/),
# `make test`, and `make docs` / `make serve` (the documentation site).
PYTHON ?= python3
VENV ?= .venv
BIN = $(VENV)/bin

.PHONY: demo test docs serve clean

PLUGINS = plugins/granular-proportional plugins/granular-strainrate

$(BIN)/granular: pyproject.toml $(addsuffix /pyproject.toml,$(PLUGINS))
	@echo "setting up $(VENV): granular, its test extra and the plugins (a few minutes the first time)"
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -qq --upgrade pip
	$(BIN)/python -m pip install -qq -e '.[test]' $(addprefix -e ,$(PLUGINS))
	touch $@

demo: $(BIN)/granular
	$(BIN)/granular reproduce --preset quick -o demo

# pytest-xdist: one worker per core, each test file on one worker (its fixtures built once)
test: $(BIN)/granular
	$(BIN)/ruff check granular tests benchmarks examples plugins mkdocs_hooks.py
	$(BIN)/python -m pytest -q -n auto --dist loadfile

# the site in site/ (or served at a local address); NO_MKDOCS_2_WARNING silences the
# theme's banner about a future MkDocs
docs: $(BIN)/granular
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

serve: $(BIN)/granular
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs serve
# The style check and the import contract of pyproject.toml, without the tests (pytest
# checks the contract too: tests/test_layers.py).
lint: $(BIN)/granular
	$(BIN)/ruff check granular tests benchmarks examples plugins mkdocs_hooks.py
	$(BIN)/lint-imports --no-cache

clean:
	rm -rf $(VENV) demo site build
