# The README's two set-up commands: `make demo` and `make test`.
# Both create .venv when it is missing and (re)install the project when pyproject.toml changes.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint install clean bench

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,batch]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/fieldroll demo -o demo_out --force

lint: $(STAMP)
	$(BIN)/ruff check fusion vision logs tools tests
	$(BIN)/mypy fusion vision logs tools

test: $(STAMP) lint
	$(BIN)/python -m pytest

# the benchmarks need the anchors (vqf, imufusion, ahrs, mahotas): the bench extra
bench: $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[dev,batch,bench]'
	$(BIN)/fieldroll bench registration --sections speed
	$(BIN)/fieldroll bench fusion
	$(BIN)/fieldroll bench replay-speed
	$(BIN)/fieldroll bench anchors
	$(BIN)/fieldroll bench surf --parts graf,timing
	$(BIN)/fieldroll bench scene --runs 20

clean:
	rm -rf $(VENV) demo_out build *.egg-info
