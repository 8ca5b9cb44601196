# material-transfer: build, demo, tests, bundles.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
CARGO ?= cargo
BUNDLE ?= models/bundles/default

.PHONY: venv build demo test test-python test-rust lint bundles bench clean

$(PY):
	python3 -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet -r models/requirements.txt

venv: $(PY)

build: $(PY)
	$(CARGO) build --release

# Starts the server on the default bundle, submits the bundled example job with curl,
# streams its progress and writes the results to out/demo.
demo: build
	bash deploy/demo.sh

# Rust first: the Python quality test drives the service binary that `cargo test` builds.
test: $(PY)
	$(MAKE) lint
	$(MAKE) test-rust
	$(MAKE) test-python

test-python: $(PY)
	cd models && ../$(PY) -m pytest

lint: $(PY)
	cd models && ../$(VENV)/bin/ruff check .
	$(CARGO) fmt --check
	$(CARGO) clippy --all-targets -- -D warnings

test-rust: $(PY)
	$(CARGO) test

bundles: $(PY)
	cd models && ../$(PY) -m mattransfer.export --config configs/tiny.json --out bundles/tiny --time-steps
	cd models && ../$(PY) -m mattransfer.export --config configs/default.json --out bundles/default --time-steps

bench: build
	bash deploy/bench.sh

clean:
	$(CARGO) clean
