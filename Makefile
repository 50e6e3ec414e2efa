# The two quick-start commands. Each creates the virtual environment and installs
# the project into it when missing (or when pyproject.toml changed since).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin

.PHONY: demo test test-fast docs docs-serve lint clean

# The main job: the quick ablation (the paper's five Table 1 rows x 3 seeds).
demo: $(VENV)/.installed
	$(BIN)/dialmat ablate --preset quick --out results/quick

test: $(VENV)/.installed $(VENV)/.installed-test
	$(BIN)/python -m pytest

# The edit-test loop: the suite without the tests marked slow (subprocess CLIs, multi-process
# DDP, real SIGKILLs, the perf runs). `make test`, which CI runs, is the whole suite.
test-fast: $(VENV)/.installed
	$(BIN)/python -m pytest -m "not slow"

# The documentation site (mkdocs-material, mkdocstrings), built strict: a broken link or a
# docstring reference that does not resolve fails the build. Output: site/.
docs: $(VENV)/.installed
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

docs-serve: $(VENV)/.installed
	$(BIN)/mkdocs serve --dev-addr 127.0.0.1:8000

lint: $(VENV)/.installed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

$(VENV)/.installed: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,plot,pretrained,docs]'
	touch $@

# What the whole suite tests beyond the demo: the Ray launcher, run tracking (MLflow,
# TensorBoard) and the fine-tuning stacks (TRL, PEFT, Lightning). `make demo` needs none.
$(VENV)/.installed-test: $(VENV)/.installed
	$(BIN)/python -m pip install --quiet -e '.[dev,plot,pretrained,docs,ray,track,finetune]'
	touch $@

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache *.egg-info
