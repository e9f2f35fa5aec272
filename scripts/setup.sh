#!/usr/bin/env bash
# Idempotent set-up for a fresh machine that has only the Rust toolchain:
# Debian's software Vulkan device for the wgpu tests, and a Python venv
# (.venv) with the iceoryx2 wheel for the example Python agent, TensorBoard
# (whose reader a test uses on the learner's event files) and skyfleet's
# Python package (python/) with PettingZoo and pytest.
# Fast when already done.
set -euo pipefail
cd "$(dirname "$0")/.."
command -v cargo >/dev/null || { echo "setup: cargo is missing: install the Rust toolchain (rustup)" >&2; exit 1; }
# A software Vulkan device (Mesa's lavapipe) so burn-wgpu runs without a GPU.
if ! ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1 || ! ldconfig -p | grep -q libvulkan.so.1; then
  command -v apt-get >/dev/null || { echo "setup: no apt-get: install Mesa's Vulkan drivers (lavapipe) and libvulkan1 by hand" >&2; exit 1; }
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
fi
# The plots' text face (PNG curves and renders draw text with it).
if [ ! -f /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] && [ -z "${SKYFLEET_FONT:-}" ]; then
  command -v apt-get >/dev/null || { echo "setup: no apt-get: install the DejaVu fonts by hand or set SKYFLEET_FONT" >&2; exit 1; }
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq fonts-dejavu-core >/dev/null
fi
# The hosts tests' stand-in hosts: network namespaces (iproute2's `ip`)
# each in its own mount namespace (util-linux's `unshare`), as root.
if [ "$(id -u)" = 0 ] && { ! command -v ip >/dev/null || ! command -v unshare >/dev/null; }; then
  command -v apt-get >/dev/null || { echo "setup: no apt-get: install iproute2 and util-linux by hand" >&2; exit 1; }
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq iproute2 util-linux >/dev/null
fi
ICEORYX2_PY=0.10.0
if ! .venv/bin/python -c "import iceoryx2, sys; sys.exit(0)" 2>/dev/null \
   || [ "$(.venv/bin/python -c 'import importlib.metadata as m; print(m.version("iceoryx2"))' 2>/dev/null)" != "$ICEORYX2_PY" ]; then
  command -v python3 >/dev/null || { apt-get update -qq && apt-get install -y -qq python3 python3-venv; }
  python3 -m venv .venv 2>/dev/null || { apt-get update -qq && apt-get install -y -qq python3-venv && python3 -m venv .venv; }
  .venv/bin/python -m pip install -q --disable-pip-version-check "iceoryx2==$ICEORYX2_PY"
fi
# TensorBoard's own reader, for the test that reads skyfleet's event files back.
TENSORBOARD_PY=2.21.0
if [ "$(.venv/bin/python -c 'import importlib.metadata as m; print(m.version("tensorboard"))' 2>/dev/null)" != "$TENSORBOARD_PY" ]; then
  .venv/bin/python -m pip install -q --disable-pip-version-check "tensorboard==$TENSORBOARD_PY"
fi
# The Python package (python/, importable as `skyfleet`) and what its tests
# and lint (ruff) use; reinstalled only when its sources change.
PY_PINS="pettingzoo==1.25.0 gymnasium==1.4.0 numpy==2.4.6 pytest==9.2.0 ruff==0.17.5"
for pin in $PY_PINS; do
  if [ "$(.venv/bin/python -c "import importlib.metadata as m; print(m.version('${pin%%==*}'))" 2>/dev/null)" != "${pin##*==}" ]; then
    .venv/bin/python -m pip install -q --disable-pip-version-check $PY_PINS
    break
  fi
done
PY_HASH="$(find python -path '*/__pycache__' -prune -o -path python/tests -prune -o -type f -print | sort | xargs sha256sum | sha256sum | cut -c1-16)"
if [ "$(cat .venv/.skyfleet-python 2>/dev/null)" != "$PY_HASH" ]; then
  .venv/bin/python -m pip install -q --disable-pip-version-check --no-deps --force-reinstall ./python
  rm -rf python/build python/*.egg-info
  echo "$PY_HASH" > .venv/.skyfleet-python
fi
echo "setup: $(cargo --version); python agent: $(.venv/bin/python -c 'import importlib.metadata as m; print("iceoryx2", m.version("iceoryx2"))')"
