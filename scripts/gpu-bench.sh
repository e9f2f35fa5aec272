#!/usr/bin/env bash
# The GPU figures of docs/PERFORMANCE.md on whatever machine runs it: SPEC's
# training schedule with `--device wgpu`, the in-process network bench on
# the device, and the criterion network benches with the wgpu device, the
# card named beside them. Writes a Markdown report (--out, default
# runs/gpu-bench/REPORT.md) to paste into docs/PERFORMANCE.md.
#
#   scripts/gpu-bench.sh                 # the real figures (release build)
#   scripts/gpu-bench.sh --quick         # a short schedule and short benches
#   scripts/gpu-bench.sh --quick --profile dev --no-criterion --policy hetgat   # what CI runs, on Mesa's software device
#
# Needs a Vulkan driver (a GPU's, or Mesa's lavapipe, which scripts/setup.sh
# installs where there is none).
set -euo pipefail
cd "$(dirname "$0")/.."

usage() {
  sed -n '2,12p' "$0" | sed 's/^# \{0,1\}//'
  exit "${1:-0}"
}

quick=0
profile=release
criterion=1
out=runs/gpu-bench/REPORT.md
policy=hetgat-encdec-masked
while [ $# -gt 0 ]; do
  case "$1" in
    --quick) quick=1 ;;
    --profile) profile="${2:?--profile needs dev or release}"; shift ;;
    --no-criterion) criterion=0 ;;
    --out) out="${2:?--out needs a file}"; shift ;;
    --policy) policy="${2:?--policy needs a network name}"; shift ;;
    -h|--help) usage 0 ;;
    *) echo "gpu-bench: unknown argument '$1'" >&2; usage 2 >&2 ;;
  esac
  shift
done
case "$profile" in
  dev) bin_dir=debug ;;
  release) bin_dir=release ;;
  *) echo "gpu-bench: --profile is dev or release, not '$profile'" >&2; exit 2 ;;
esac
# --quick: one update of two minibatches (a software device takes about a
# second a minibatch), benches of a few seconds.
if [ "$quick" = 1 ]; then
  decisions=96; bench_s=2; crit=(--warm-up-time 1 --measurement-time 2)
  schedule=(--envs 4 --config "$(dirname "$out")/quick.toml")
else
  decisions=300000; bench_s=10; crit=()
  schedule=()
fi

# Mesa's software device where no Vulkan driver is installed (idempotent).
if ! ldconfig -p | grep -q libvulkan.so.1 || ! ls /usr/share/vulkan/icd.d/*.json >/dev/null 2>&1; then
  ./scripts/setup.sh
fi

# The card, by the first tool that can name it.
card() {
  if command -v nvidia-smi >/dev/null && nvidia-smi -L >/dev/null 2>&1; then
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | head -1
  elif command -v vulkaninfo >/dev/null && vulkaninfo --summary >/dev/null 2>&1; then
    vulkaninfo --summary 2>/dev/null | sed -n 's/^ *deviceName *= *//p' | paste -sd ';' -
  else
    local icds
    icds=$(ls /usr/share/vulkan/icd.d/ 2>/dev/null | paste -sd ',' -)
    echo "not named (no nvidia-smi or vulkaninfo); Vulkan drivers installed: ${icds:-none}"
  fi
}
CARD=$(card)
echo "gpu-bench: card: $CARD"

target="${CARGO_TARGET_DIR:-target}"
# dev: the build scripts/test.sh makes (its targets, so its features);
# release: README's GPU build.
if [ "$profile" = dev ]; then
  cargo build --workspace --features gpu --tests
else
  cargo build --release --workspace --features gpu
fi
skyfleet="$target/$bin_dir/skyfleet"

work=$(dirname "$out")/run
rm -rf "$work"
mkdir -p "$work"
if [ "$quick" = 1 ]; then
  printf 'batch_decisions = 96\nminibatch = 48\nepochs = 1\neval_every = 0\n' > "$(dirname "$out")/quick.toml"
fi

echo "gpu-bench: training $policy for $decisions decisions on wgpu"
start=$(date +%s%N)
"$skyfleet" train --device wgpu --policy "$policy" --decisions "$decisions" "${schedule[@]}" --out "$work/train" --json \
  > "$work/train.json"
train_wall=$(python3 -c "import sys; print((int(sys.argv[1]) - int(sys.argv[2])) / 1e9)" "$(date +%s%N)" "$start")

echo "gpu-bench: in-process network bench on wgpu and on the cpu"
"$skyfleet" bench --preset train-oneshot --policy "$policy" --device wgpu --seconds "$bench_s" --json \
  > "$work/bench-wgpu.json"
"$skyfleet" bench --preset train-oneshot --policy "$policy" --device cpu --seconds "$bench_s" --json \
  > "$work/bench-cpu.json"

if [ "$criterion" = 1 ]; then
  echo "gpu-bench: criterion network benches (wgpu and cpu)"
  SKYFLEET_BENCH_WGPU=1 cargo bench -p policy --features gpu --bench networks -- "${crit[@]}" \
    2>&1 | tee "$work/criterion.txt"
fi

# The figures, read back from what the commands wrote.
field() { python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print(d$2)" "$1"; }
result="$work/train/result.json"
{
  echo "# GPU figures, $(date -u +%Y-%m-%d)"
  echo
  echo "- card: $CARD"
  echo "- host: $(nproc) cores, $(uname -m), $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //')"
  echo "- commit: $(git rev-parse --short HEAD 2>/dev/null || echo unknown), build profile $profile"
  echo
  echo "## Training (\`skyfleet train --device wgpu --policy $policy --decisions $decisions\`)"
  echo
  echo "| wall (s, whole command) | learner wall (s) | decisions/s | updates/s | collection | update | publication | last window reward |"
  echo "|---|---|---|---|---|---|---|---|"
  printf '| %.1f | %.1f | %.0f | %.3f | %.1f %% | %.1f %% | %.2f %% | %.1f |\n' \
    "$train_wall" "$(field "$result" "['wall_s']")" "$(field "$result" "['decisions_per_s']")" \
    "$(field "$result" "['updates_per_s']")" \
    "$(field "$result" "['collect_share']*100")" "$(field "$result" "['update_share']*100")" \
    "$(field "$result" "['publish_share']*100")" "$(field "$result" "['last_fleet_reward']")"
  echo
  echo "## In-process network bench (\`skyfleet bench --preset train-oneshot --policy $policy --seconds $bench_s\`)"
  echo
  echo "| device | decisions/s |"
  echo "|---|---|"
  printf '| wgpu | %.1f |\n' "$(field "$work/bench-wgpu.json" "['decisions_per_s']")"
  printf '| cpu | %.1f |\n' "$(field "$work/bench-cpu.json" "['decisions_per_s']")"
  if [ "$criterion" = 1 ]; then
    echo
    echo "## Criterion network benches (\`SKYFLEET_BENCH_WGPU=1 cargo bench -p policy --features gpu --bench networks\`)"
    echo
    echo '```'
    grep -E '^(forward|update)/|time:' "$work/criterion.txt" | grep -v 'change' || true
    echo '```'
  fi
} > "$out"
echo "gpu-bench: wrote $out"
cat "$out"
