# Sourced by the benches across hosts (scripts/hosts-bench.sh,
# scripts/train-hosts-bench.sh): `hosts_setup NAME N` checks for root,
# builds the release binaries (skyfleet's and skyfleet-hosts), makes a work
# folder and stand-in hosts: network namespace ${tag}l (the listener's) and
# ${tag}h0 .. ${tag}h(N-1), host i joined to the listener's by a veth pair,
# reaching it at 10.(250+i).77.1; all removed on exit. Then `on NS CMD...`
# runs CMD there with a private /dev/shm and /tmp, `now` is the clock, and
# `$work/cpu.py CMD...` runs CMD and prints its CPU seconds (with its
# children's) as stderr's last line, `cpu S`.
hosts_setup() {
  local name=$1 n=$2 i
  [ "$(id -u)" = 0 ] || { echo "$name: needs root (network and mount namespaces)" >&2; exit 1; }
  target="${CARGO_TARGET_DIR:-target}"
  cargo build -q --release --workspace
  cargo build -q --release --manifest-path hosts/Cargo.toml --target-dir "$target"
  bin="$(cd "$target/release" && pwd)"
  case "$bin" in /tmp/*) echo "$name: the binaries are under /tmp, which each host replaces" >&2; exit 1 ;; esac
  tag="sf$$"
  hosts_n=$n
  work="$(mktemp -d -p "$(cd "$target" && pwd)")"
  trap hosts_cleanup EXIT
  ip netns add "${tag}l"; ip -n "${tag}l" link set lo up
  for i in $(seq 0 $((n - 1))); do
    ip netns add "${tag}h$i"; ip -n "${tag}h$i" link set lo up
    ip link add "${tag}a$i" type veth peer name "${tag}b$i"
    ip link set "${tag}a$i" netns "${tag}l"; ip link set "${tag}b$i" netns "${tag}h$i"
    ip -n "${tag}l" addr add "10.$((250 + i)).77.1/24" dev "${tag}a$i"; ip -n "${tag}l" link set "${tag}a$i" up
    ip -n "${tag}h$i" addr add "10.$((250 + i)).77.2/24" dev "${tag}b$i"; ip -n "${tag}h$i" link set "${tag}b$i" up
  done
  cat > "$work/cpu.py" <<'PY'
import resource, subprocess, sys
r = subprocess.run(sys.argv[1:])
u = resource.getrusage(resource.RUSAGE_CHILDREN)
print("cpu", u.ru_utime + u.ru_stime, file=sys.stderr)
sys.exit(r.returncode)
PY
}

hosts_cleanup() {
  local ns
  for ns in "${tag}l" $(seq -f "${tag}h%g" 0 $((hosts_n - 1))); do
    ip netns pids "$ns" 2>/dev/null | xargs -r kill -9
    ip netns del "$ns" 2>/dev/null || true
  done
  rm -rf "$work"
}

on() { local ns=$1; shift; ip netns exec "$ns" unshare --mount --propagation private sh -c 'mount -t tmpfs none /dev/shm && mount -t tmpfs none /tmp && exec "$@"' sh "$@"; }

now() { date +%s.%N; }
