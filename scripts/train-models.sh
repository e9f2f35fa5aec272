#!/usr/bin/env bash
# Trains the shipped networks with SPEC's full schedule (train-oneshot,
# 300,000 decisions), three seeds each (`--seed S --init-seed S`), then
# evaluates every final model (sampling, as trained, and `--actions mode`)
# and the baselines on train-oneshot and table1-row2 (20 episodes, seed
# 9000001) and draws the curves of seed 0.
# Each run lands in runs/models/NET-sS/; a finished run is not redone, an
# interrupted one is resumed. RUNS overrides the set. The figures
# of docs/RESULTS.md and models/README.md come from runs/models/summary.md.
set -euo pipefail
cd "$(dirname "$0")/.."
# RUNS lists NET:SEED pairs, in the order they are trained.
RUNS="${RUNS:-$(for s in 0 1 2; do for n in hetgat hetgcn hetgat-encdec-masked-ego hetgat-encdec-ego hetgat-encdec-masked-dself hetgat-encdec-dself hetgat-encdec-masked hetgat-encdec; do printf '%s:%s ' "$n" "$s"; done; done)}"
PRESETS="train-oneshot table1-row2"
cargo build --release --workspace
bin="${CARGO_TARGET_DIR:-target}/release/skyfleet"
out=runs/models
mkdir -p "$out"
evaluate() { # NAME PRESET ARGS...
  local name=$1 preset=$2; shift 2
  local f="$out/eval-$name-$preset.json"
  [ -s "$f" ] || "$bin" eval --preset "$preset" --episodes 20 --seed 9000001 --json "$@" > "$f"
}
for p in $PRESETS; do
  for b in random greedy odla; do evaluate "$b" "$p" --policy "$b"; done
done
for pair in $RUNS; do
  net=${pair%%:*} seed=${pair##*:}
  run="$out/$net-s$seed"
  if [ ! -s "$run/result.json" ]; then
    resume=()
    [ -d "$run/checkpoints" ] && resume=(--resume)
    start=$(date +%s)
    "$bin" train --policy "$net" --seed "$seed" --init-seed "$seed" --out "$run" "${resume[@]}" --json > "$run.train.json"
    echo "$net seed $seed: $(( $(date +%s) - start )) s wall" | tee -a "$out/walls.txt"
  fi
  for p in $PRESETS; do
    evaluate "$net-s$seed" "$p" --policy "$net" --weights "$run/final.bpk"
    evaluate "$net-s$seed-mode" "$p" --policy "$net" --weights "$run/final.bpk" --actions mode
  done
done
# The curves: each network's lowest-seeded run.
curves=()
for d in $(ls -d "$out"/*-s[0-9] | sort); do
  net=$(basename "${d%-s[0-9]}")
  [ -s "$d/metrics.jsonl" ] && ! printf '%s\n' "${curves[@]}" | grep -q "^$net=" && curves+=("$net=$d")  || true
done
"$bin" curves "${curves[@]}" --out "$out/curves.png"
"$bin" curves "${curves[@]}" --out "$out/curves.svg"
python3 - "$out" $PRESETS <<'PY' | tee "$out/summary.md"
import json, statistics, sys, glob, os
out, presets = sys.argv[1], sys.argv[2:]
def reward(name, preset):
    with open(f"{out}/eval-{name}-{preset}.json") as f:
        return json.load(f)["fleet_reward"]["mean"]
print("| policy | seeds | " + " | ".join(f"{p} fleet reward (mean +- std over seeds) | % of ODLA" for p in presets) + " |")
print("|---|---|" + "---|---|" * len(presets))
for b in ["random", "greedy", "odla"]:
    print(f"| {b} | - | " + " | ".join(f"{reward(b, p):.1f} | {100 * reward(b, p) / reward('odla', p):.1f} %" for p in presets) + " |")
nets = sorted({os.path.basename(d).rsplit("-s", 1)[0] for d in glob.glob(f"{out}/*-s[0-9]") if os.path.isdir(d)})
for net in nets:
    for rule, tail in [("", ""), (" (mode)", "-mode")]:
        seeds = sorted(int(d.rsplit("-s", 1)[1]) for d in glob.glob(f"{out}/{net}-s[0-9]") if os.path.exists(f"{out}/eval-{net}-s{d.rsplit('-s', 1)[1]}{tail}-{presets[0]}.json"))
        if not seeds:
            continue
        cells = []
        for p in presets:
            xs = [reward(f"{net}-s{s}{tail}", p) for s in seeds]
            sd = statistics.stdev(xs) if len(xs) > 1 else 0.0
            m = statistics.mean(xs)
            cells.append(f"{m:.1f} +- {sd:.1f} ({', '.join(f'{x:.1f}' for x in xs)}) | {100 * m / reward('odla', p):.1f} %")
        print(f"| {net}{rule} | {','.join(map(str, seeds))} | " + " | ".join(cells) + " |")
PY
