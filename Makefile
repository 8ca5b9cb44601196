# material-transfer: build, demo, tests, bundles.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
CARGO ?= cargo
BUNDLE ?= models/bundles/default

.PHONY: venv build demo test test-python test-rust test-api test-browser test-deploy lint bundles bench fuzz clean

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

# Rust first: the API property run and the Python quality test drive the service binary that
# `cargo test` builds.
test: $(PY)
	$(MAKE) lint
	$(MAKE) test-rust
	$(MAKE) test-browser
	$(MAKE) test-api
	$(MAKE) test-deploy
	$(MAKE) test-python

# schemathesis over proto/openapi.yaml against the real server (docs/testing.md).
test-api: $(VENV)/.schemathesis
	$(PY) -m pytest -q -p no:cacheprovider tests/schemathesis

$(VENV)/.schemathesis: tests/schemathesis/requirements.txt | $(PY)
	$(PIP) install --quiet -r tests/schemathesis/requirements.txt
	touch $@

# deploy/ checked offline: hadolint, kustomize, the Kubernetes schemas, probes against the binary.
test-deploy: $(VENV)/.deploy-tools
	$(PY) -m pytest -q -p no:cacheprovider tests/deploy

$(VENV)/.deploy-tools: tests/deploy/requirements.txt | $(PY)
	$(PIP) install --quiet -r tests/deploy/requirements.txt
	touch $@

# libFuzzer on each fuzz target for FUZZ_SECONDS; needs nightly Rust and cargo-fuzz (docs/testing.md).
FUZZ_SECONDS ?= 60
fuzz:
	for t in spec image; do \
		mkdir -p fuzz/corpus/$$t && \
		$(CARGO) +nightly fuzz run $$t fuzz/corpus/$$t fuzz/seeds/$$t -- -max_total_time=$(FUZZ_SECONDS) || exit 1; \
	done

# The web page in headless Chromium (Debian's `chromium`) against the real server on the tiny
# bundle; skipped without chromium, failing under CI=true. Screenshot and ZIP: target/browser-test.
test-browser:
	cd tests/browser && npm ci --no-audit --no-fund --silent && node --test page.test.mjs

test-python: $(PY)
	cd models && ../$(PY) -m pytest

# clippy-driver compiles this package's own crates (cargo's RUSTC_WORKSPACE_WRAPPER, as `cargo
# clippy` itself does, with its lints denied by CLIPPY_ARGS in cargo-clippy's encoding), so `make
# lint` builds every target once with clippy's lints and `make test-rust` runs that build: one
# compile of the crate instead of a clippy pass and a test build. Dependencies are shared with
# plain `cargo` builds.
CLIPPY_BUILD = RUSTC_WORKSPACE_WRAPPER="$$(command -v clippy-driver || echo clippy-driver-missing)" \
	CLIPPY_ARGS="-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__"
# The tests build with the CUDA execution provider's code too (it needs no CUDA to compile or to
# run on the CPU), so CI keeps `--features cuda` compiling at no extra build.
TEST_FEATURES = --features cuda

lint: $(PY)
	cd models && ../$(VENV)/bin/ruff check .
	$(CARGO) fmt --check
	$(CLIPPY_BUILD) $(CARGO) test --no-run --all-targets $(TEST_FEATURES)

test-rust: $(PY)
	$(CLIPPY_BUILD) $(CARGO) test $(TEST_FEATURES)

bundles: $(PY)
	cd models && ../$(PY) -m mattransfer.bundle.export --config configs/tiny.json --out bundles/tiny --time-steps
	cd models && ../$(PY) -m mattransfer.bundle.export --config configs/default.json --out bundles/default --time-steps

bench: build
	bash deploy/bench.sh

clean:
	$(CARGO) clean
