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
test: setup
	$(CARGO) fmt --all -- --check
	bash scripts/k8s-check.sh
	$(CARGO) test --workspace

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
