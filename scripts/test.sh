#!/usr/bin/env bash
# README's test command: set-up, formatting, clippy and rustdoc with
# warnings denied, every test of the default build, the Python package's
# tests (pytest) on the binaries it built, then the tests that
# need burn's wgpu backend (on Mesa's software Vulkan device) with the
# `gpu` feature. Both feature sets share one target
# dir: cargo keeps each build, so neither rebuilds the other.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"
# Mesa's software Vulkan wants a private runtime dir.
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/skyfleet-xdg-$(id -u)}"
mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
./scripts/setup.sh
# House rules first: formatting, lints and docs without a warning.
cargo fmt --all --check
cargo clippy --workspace --all-targets -- -D warnings
RUSTDOCFLAGS="-D warnings" cargo doc --workspace --no-deps
cargo build --workspace --all-targets
# The soak plays for minutes here (20 s in a plain `cargo test`).
SKYFLEET_SOAK_S="${SKYFLEET_SOAK_S:-120}" cargo test --workspace --all-targets
# Runs across hosts: hosts/ is a workspace of its own (Zenoh stays out of
# the main build), built into the same target dir, beside the binaries its
# tests start in network namespaces.
hosts=(--manifest-path hosts/Cargo.toml --target-dir "${CARGO_TARGET_DIR:-target}")
cargo fmt --manifest-path hosts/Cargo.toml --check
cargo clippy "${hosts[@]}" --all-targets -- -D warnings
cargo test "${hosts[@]}"
# The Python package against the binaries just built, after its lint.
.venv/bin/ruff check
SKYFLEET_BIN_DIR="${CARGO_TARGET_DIR:-target}/debug" .venv/bin/python -m pytest -q -p no:cacheprovider python/tests
# The GPU path: the same tests that need wgpu, built with the feature.
# `--tests` builds every workspace binary the tests start (learner,
# agent-worker) with the feature too. Both steps select the same targets
# (every member's tests, so every member's dev-dependencies count in the
# feature resolution): naming only some test targets resolves other
# features for crates the wgpu stack shares, and part of it builds twice.
cargo build --workspace --features gpu --tests
cargo test --workspace --features gpu --tests -- \
  cpu_and_wgpu_agree network_policies_with_weights_and_devices on_the_gpu
# The GPU figures' script (docs/PERFORMANCE.md), short, on the build above
# and Mesa's software device: it runs every step it would run on a GPU
# but the criterion benches (a release build of the wgpu stack), and its
# report must name the device and hold the figures.
gpu_report="${TMPDIR:-/tmp}/skyfleet-gpu-bench/REPORT.md"
./scripts/gpu-bench.sh --quick --profile dev --no-criterion --policy hetgat --out "$gpu_report" >/dev/null
grep -q '^- card: ' "$gpu_report"
grep -Eq '^\| [0-9.]+ \| [0-9.]+ \| [0-9.]+ \| [0-9.]+ \| [0-9.]+ % \| [0-9.]+ % \| [0-9.]+ % \| -?[0-9.]+ \|$' "$gpu_report"
grep -Eq '^\| wgpu \| [0-9.]+ \|$' "$gpu_report"
