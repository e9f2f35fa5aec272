#!/usr/bin/env bash
# The bridge's bench (docs/PERFORMANCE.md, "Across hosts"): one rollout host
# in a network namespace (private /dev/shm and /tmp), a random policy, no
# learner; the same rollout played on that host alone, then shared through
# skyfleet-hosts with the listener in a second namespace, in one run.
# Prints decisions/s of each, their ratio, bytes a decision on the wire and
# the listener's CPU per million decisions. With --remote-agent: the same
# rollout with its agent on this host, then on the other namespace's agent
# host (`rollout --remote-agent`), and the round trip's cost per active
# timestep. Needs root (namespaces).
#   scripts/hosts-bench.sh [--episodes N] [--preset P] [--envs N] [--workers W] [--part N] [--remote-agent]
set -euo pipefail
cd "$(dirname "$0")/.."
episodes=400 preset=table1-row6 envs=8 workers=2 part=50 remote=
while [ $# -gt 0 ]; do
  case "$1" in
    --episodes) episodes=$2; shift 2 ;;
    --preset) preset=$2; shift 2 ;;
    --envs) envs=$2; shift 2 ;;
    --workers) workers=$2; shift 2 ;;
    --part) part=$2; shift 2 ;;
    --remote-agent) remote=1; shift ;;
    *) echo "hosts-bench: unknown flag $1" >&2; exit 2 ;;
  esac
done
. scripts/netns-hosts.sh
hosts_setup hosts-bench 1
run=(--preset "$preset" --policy random --episodes "$episodes" --seed 1)

if [ -n "$remote" ]; then
  t0=$(now)
  on "${tag}h0" "$bin/skyfleet" rollout "${run[@]}" --envs "$envs" --workers "$workers" --json > "$work/local.json"
  t1=$(now)
  on "${tag}l" "$bin/skyfleet-hosts" agent-host --listen tcp/0.0.0.0:7448 --secret-file "$work/agents.secret" \
    --runs 1 -- "$bin/agent-worker" --policy random 2> "$work/agents.err" &
  agents=$!
  while [ ! -f "$work/agents.secret" ]; do sleep 0.02; done
  t2=$(now)
  on "${tag}h0" "$bin/skyfleet" rollout "${run[@]}" --envs "$envs" --workers "$workers" --json \
    --remote-agent tcp/10.250.77.1:7448 --secret-file "$work/agents.secret" > "$work/remote.json" 2> "$work/remote.err"
  t3=$(now)
  wait "$agents"
  python3 - "$work" "$t0" "$t1" "$t2" "$t3" <<'EOF'
import json, re, sys
work, t0, t1, t2, t3 = sys.argv[1], *map(float, sys.argv[2:])
local = json.load(open(f"{work}/local.json"))
remote = json.load(open(f"{work}/remote.json"))
shards = [tuple(map(int, m)) for m in re.findall(
    r"export-shard \d+: (\d+) observations in (\d+) batches out \((\d+) bytes\), (\d+) action batches in \((\d+) bytes\)",
    open(f"{work}/remote.err").read())]
keys = ["fleet_reward", "requests", "delivered", "decisions"]
same = all(local[k] == remote[k] for k in keys)
d = remote["decisions"]
trips = max(s[1] for s in shards)
wire = sum(s[2] + s[4] for s in shards)
lw, rw = t1 - t0, t3 - t2
print(f"decisions              {d} ({remote['episodes']} episodes, {len(shards)} shards)")
print(f"agent on this host     {d / lw:,.0f} decisions/s ({lw:.2f} s wall)")
print(f"agent on the other     {d / rw:,.0f} decisions/s ({rw:.2f} s wall)")
print(f"wall ratio             {rw / lw:.3f}x")
print(f"round trips            {trips} (the busiest shard's batches: an active timestep each)")
print(f"round trip's cost      {(rw - lw) / trips * 1e6:,.0f} us an active timestep")
print(f"bytes on the wire      {wire} ({wire / d:,.0f} a decision, both ways)")
print(f"same report            {same}")
EOF
  exit 0
fi

t0=$(now)
on "${tag}h0" "$bin/skyfleet" rollout "${run[@]}" --envs "$envs" --workers "$workers" --json > "$work/local.json"
t1=$(now)
on "${tag}l" python3 "$work/cpu.py" "$bin/skyfleet-hosts" rollout --listen tcp/0.0.0.0:7447 \
  --secret-file "$work/run.secret" "${run[@]}" --part "$part" --json > "$work/bridge.json" 2> "$work/listener.err" &
listener=$!
while [ ! -f "$work/run.secret" ]; do sleep 0.02; done
t2=$(now)
on "${tag}h0" "$bin/skyfleet-hosts" actor --connect tcp/10.250.77.1:7447 --secret-file "$work/run.secret" \
  --envs "$envs" --workers "$workers" --name bench 2> "$work/actor.err"
wait "$listener"
t3=$(now)
python3 - "$work" "$t0" "$t1" "$t2" "$t3" <<'EOF'
import json, sys
work, t0, t1, t2, t3 = sys.argv[1], *map(float, sys.argv[2:])
local = json.load(open(f"{work}/local.json"))
bridge = json.load(open(f"{work}/bridge.json"))
cpu = [l for l in open(f"{work}/listener.err") if l.startswith("cpu ")]
cpu = float(cpu[-1].split()[1]) if cpu else float("nan")
assert local["decisions"] == bridge["decisions"], (local["decisions"], bridge["decisions"])
keys = ["fleet_reward", "requests", "delivered", "decisions"]
same = all(local[k] == bridge[k] for k in keys)
d = bridge["decisions"]
lw, bw = t1 - t0, t3 - t2
print(f"decisions            {d} ({bridge['episodes']} episodes)")
print(f"one host, alone      {d / lw:,.0f} decisions/s ({lw:.2f} s wall, its own launcher's clock)")
print(f"through the bridge   {d / bw:,.0f} decisions/s ({bw:.2f} s wall, actor start to report)")
print(f"wall ratio           {bw / lw:.3f}x")
print(f"bytes on the wire    {bridge['bytes_received']} ({bridge['bytes_per_decision']:.2f} a decision)")
print(f"listener CPU         {cpu:.3f} s ({cpu / d * 1e6:.2f} s per million decisions)")
print(f"same report          {same}")
EOF
