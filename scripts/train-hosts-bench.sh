#!/usr/bin/env bash
# Training over rollout hosts, measured (docs/PERFORMANCE.md, "Training
# across hosts"); network namespaces as hosts (private /dev/shm and /tmp),
# release build, in one run. Needs root.
#
# --collect (default): random agents, no learner update (the learner
#   collects each window and publishes the same weights as the next
#   version): decisions/s one rollout host delivers through the bridge to
#   the learner's host, beside the same windows on that host alone; bytes a
#   decision on the wire; the learner's host's bridge CPU per million decisions.
# --train: a real training run (`skyfleet train`, its network agents and
#   learner) on one host, then over 2 rollout hosts (half the worlds each)
#   with the learner on a third: each wall, and their ratio.
#   scripts/train-hosts-bench.sh [--collect|--train] [--windows K] [--batch B] [--envs N] [--workers W] [--decisions D]
set -euo pipefail
cd "$(dirname "$0")/.."
mode=collect windows=40 batch=8192 envs=8 workers=2 decisions=24000 preset=train-oneshot
while [ $# -gt 0 ]; do
  case "$1" in
    --collect) mode=collect; shift ;;
    --train) mode=train; shift ;;
    --windows) windows=$2; shift 2 ;;
    --batch) batch=$2; shift 2 ;;
    --envs) envs=$2; shift 2 ;;
    --workers) workers=$2; shift 2 ;;
    --decisions) decisions=$2; shift 2 ;;
    --preset) preset=$2; shift 2 ;;
    *) echo "train-hosts-bench: unknown flag $1" >&2; exit 2 ;;
  esac
done
. scripts/netns-hosts.sh
hosts_setup train-hosts-bench 2
net=hetgat-encdec-masked-ego

if [ "$mode" = collect ]; then
  # One host alone: its daemon, random agents and the collecting learner.
  cat > "$work/alone.sh" <<EOF
"$bin/env-daemon" --run-id alone --preset $preset --workers $workers --envs $envs --train-batch $batch --seed 1 --policy-name random > /dev/null &
for s in \$(seq 0 $((workers - 1))); do "$bin/agent-worker" --run-id alone --shard \$s --policy random --fixed-in-training > /dev/null & done
"$bin/learner" --run-id alone --policy $net --out "$work/alone" --collect-only-windows $windows
wait
EOF
  on "${tag}h0" sh "$work/alone.sh" > "$work/alone.out" 2> "$work/alone.err" || { cat "$work/alone.err" >&2; exit 1; }
  # Through the bridge: the learner's side in namespace l (the mirror and
  # the learner share its /dev/shm), the host in h0.
  cat > "$work/bridged.sh" <<EOF
python3 "$work/cpu.py" "$bin/skyfleet-hosts" train-listen --listen tcp/0.0.0.0:7447 \
  --run-id bridged --secret-file "$work/run.secret" --preset $preset --policy random \
  --envs $envs --train-batch $batch --seed 1 --books "$work/books.json" \
  > "$work/mirror.out" 2> "$work/mirror.err" &
while ! grep -qx ready "$work/mirror.out" 2>/dev/null; do sleep 0.02; done
"$bin/learner" --run-id bridged --policy $net --out "$work/bridged" --collect-only-windows $windows
wait
EOF
  on "${tag}l" sh "$work/bridged.sh" > "$work/bridged.out" &
  side=$!
  while [ ! -f "$work/run.secret" ]; do sleep 0.02; done
  on "${tag}h0" "$bin/skyfleet-hosts" actor --connect tcp/10.250.77.1:7447 --secret-file "$work/run.secret" \
    --envs "$envs" --workers "$workers" --name h0 2> "$work/actor.err"
  wait "$side"
  python3 - "$work" <<'EOF'
import json, sys
work = sys.argv[1]
res = lambda f: json.loads(next(l for l in open(f) if l.startswith("result "))[7:])
alone, bridged = res(f"{work}/alone.out"), res(f"{work}/bridged.out")
books = json.load(open(f"{work}/books.json"))
cpu = [l for l in open(f"{work}/mirror.err") if l.startswith("cpu ")]
cpu = float(cpu[-1].split()[1]) if cpu else float("nan")
d = bridged["decisions"]
assert bridged["received"] == d and alone["received"] == alone["decisions"], (alone, bridged)
print(f"windows              {bridged['windows']} of {d // bridged['windows']} decisions ({d} in all)")
print(f"one host, alone      {alone['decisions_per_s']:,.0f} decisions/s ({alone['wall_s']:.2f} s)")
print(f"through the bridge   {bridged['decisions_per_s']:,.0f} decisions/s ({bridged['wall_s']:.2f} s)")
print(f"wall ratio           {bridged['wall_s'] / alone['wall_s']:.3f}x")
print(f"bytes on the wire    {books['bytes_received']} ({books['bytes_per_decision']:,.0f} a decision)")
print(f"bridge CPU (learner's host) {cpu:.2f} s ({cpu / d * 1e6:.2f} s per million decisions)")
EOF
  exit 0
fi

# --train: the same training run on one host, then over two rollout hosts.
cfg="$work/train.toml"
printf 'eval_every = 0\ncheckpoint_every = 0\n' > "$cfg"
run=(train --preset "$preset" --policy "$net" --decisions "$decisions" --envs "$envs" --seed 3 --config "$cfg" --json)
t0=$(now)
on "${tag}h0" "$bin/skyfleet" "${run[@]}" --workers "$workers" --out "$work/one" > /dev/null
t1=$(now)
on "${tag}l" "$bin/skyfleet" "${run[@]}" --out "$work/two" --listen tcp/0.0.0.0:7447 \
  --secret-file "$work/train.secret" > /dev/null 2> "$work/two.err" &
learner=$!
while [ ! -f "$work/train.secret" ]; do sleep 0.02; done
t2=$(now)
half=$((envs / 2)) hw=$(( (workers + 1) / 2 ))
on "${tag}h0" "$bin/skyfleet-hosts" actor --connect tcp/10.250.77.1:7447 --secret-file "$work/train.secret" \
  --envs "$half" --workers "$hw" --name h0 2> "$work/h0.err" &
a=$!
while ! grep -q 'h0 plays worlds' "$work/two.err"; do sleep 0.02; done
on "${tag}h1" "$bin/skyfleet-hosts" actor --connect tcp/10.251.77.1:7447 --secret-file "$work/train.secret" \
  --envs "$((envs - half))" --workers "$hw" --name h1 2> "$work/h1.err" &
b=$!
wait "$learner" "$a" "$b"
t3=$(now)
python3 - "$work" "$t0" "$t1" "$t2" "$t3" <<'EOF'
import json, sys
work, t0, t1, t2, t3 = sys.argv[1], *map(float, sys.argv[2:])
one, two = (json.load(open(f"{work}/{d}/result.json")) for d in ("one", "two"))
rows = lambda d: [{k: v for k, v in json.loads(l).items() if not k.endswith("_s") and k != "decisions_per_s"}
                  for l in open(f"{work}/{d}/metrics.jsonl")]
books = json.load(open(f"{work}/two/hosts.json"))
lw, tw = t1 - t0, t3 - t2
print(f"decisions            {two['decisions']} in {two['updates']} updates")
print(f"one host             {lw:.1f} s wall (learner's own clock {one['wall_s']:.1f} s)")
print(f"two rollout hosts    {tw:.1f} s wall (learner's own clock {two['wall_s']:.1f} s)")
print(f"wall ratio           {tw / lw:.3f}x (learner's clocks {two['wall_s'] / one['wall_s']:.3f}x)")
print(f"bytes on the wire    {books['bytes_per_decision']:,.0f} a decision")
print(f"same metrics rows    {rows('one') == rows('two')}")
EOF
