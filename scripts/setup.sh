#!/usr/bin/env bash
# Idempotent set-up for a fresh machine that has only the Rust toolchain.
# Today the build needs nothing beyond cargo; the shared-memory issue adds the
# Python agent's venv here and the policy issue adds Debian's software Vulkan.
set -euo pipefail
command -v cargo >/dev/null || { echo "setup: cargo is missing: install the Rust toolchain (rustup)" >&2; exit 1; }
echo "setup: $(cargo --version)"
