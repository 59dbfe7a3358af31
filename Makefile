# vlngpt: the two fresh-machine entry points are `make run` and `make test`.
.PHONY: setup build run test bench lint fmt install

CARGO ?= cargo

setup:
	bash scripts/setup.sh

build: setup
	$(CARGO) build --workspace

# The main job: local mode on the embedded default (pre-training, online fine-tuning over
# loopback gRPC, goal-blind evaluation with confidence intervals).
run: setup
	$(CARGO) run -p vlngpt -- local

# Sets up and runs every test (R2R data from ../shared/data/r2r; required when CI=true).
# The container images are built from the test build's binaries without their libtorch layer
# (scripts/image.sh --reduced: libtorch is mounted at run time) and run as a cluster by
# cli/tests/k8s_manifests.rs; `scripts/image.sh` alone builds and runs the full image.
test: setup
	$(CARGO) fmt --all -- --check
	bash scripts/k8s-check.sh
	$(CARGO) test --workspace --no-run
	rm -f target/image/test-env
	bash scripts/image.sh build --reduced --bin-dir target/debug \
	  || { [ "$${CI:-}" != true ] && echo "[image] not built: the container test skips (under CI=true it fails)"; }
	env $$(cat target/image/test-env 2>/dev/null) $(CARGO) test --workspace

# Installs a vlngpt that runs from anywhere (PREFIX, default ~/.local; see scripts/install.sh).
PREFIX ?= $(HOME)/.local
install: setup
	$(CARGO) build --release -p vlngpt -p vlngpt-replay
	bash scripts/install.sh --prefix $(PREFIX) --from target/release

# Benchmarks (release build): figures printed and written to bench-results/.
bench: setup
	$(CARGO) build --release -p vlngpt-replay --bin vlngpt-replay
	$(CARGO) run --release -p vlngpt-bench

lint:
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --workspace --all-targets -- -D warnings

fmt:
	$(CARGO) fmt --all
