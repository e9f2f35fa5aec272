//! What the tests of runs across hosts share: stand-in hosts (network
//! namespaces, each process in its own mount namespace with private
//! /dev/shm and /tmp) and processes whose stderr is read as it comes.
// Each test binary uses its own part of it.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

static NEXT: AtomicU32 = AtomicU32::new(0);

/// The binaries' directory: skyfleet-hosts and, built by the root
/// workspace into the same target dir, skyfleet, env-daemon, agent-worker.
pub fn bin_dir() -> PathBuf {
    Path::new(env!("CARGO_BIN_EXE_skyfleet-hosts"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// Why these tests cannot run here, if they cannot.
pub fn cannot_run() -> Option<String> {
    if unsafe { libc::geteuid() } != 0 {
        return Some("not root: network and mount namespaces need root (CI runs as root)".into());
    }
    for tool in ["ip", "unshare"] {
        let found = Command::new("sh")
            .args(["-c", &format!("command -v {tool}")])
            .stdout(Stdio::null())
            .status()
            .map(|s| s.success())
            .unwrap_or(false);
        if !found {
            return Some(format!(
                "`{tool}` is missing (scripts/setup.sh installs it)"
            ));
        }
    }
    let dir = bin_dir();
    if dir.starts_with("/tmp") {
        return Some(format!(
            "the binaries are under /tmp ({}), which each stand-in host replaces with its own tmpfs",
            dir.display()
        ));
    }
    for b in ["skyfleet", "env-daemon", "agent-worker"] {
        assert!(
            dir.join(b).is_file(),
            "{b} is not beside skyfleet-hosts in {}: build the root workspace into the same target dir first (scripts/test.sh does)",
            dir.display()
        );
    }
    None
}

#[macro_export]
macro_rules! need_hosts {
    () => {
        if let Some(why) = cannot_run() {
            eprintln!("skipped: {why}");
            return;
        }
    };
}

pub fn sh(cmd: &str) {
    let out = Command::new("sh").args(["-c", cmd]).output().unwrap();
    assert!(
        out.status.success(),
        "`{cmd}`: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A stand-in host's shell: a tmpfs on /dev/shm and on /tmp, the checkout
/// `$1` (if any) bound back in place, then the command.
pub const ON_HOST: &str = r#"keep="$1"; shift
mount -t tmpfs none /dev/shm || exit 1
if [ -n "$keep" ]; then mkdir /dev/shm/.keep && mount --bind "$keep" /dev/shm/.keep || exit 1; fi
mount -t tmpfs none /tmp || exit 1
if [ -n "$keep" ]; then mkdir -p "$keep" && mount --move /dev/shm/.keep "$keep" && rmdir /dev/shm/.keep || exit 1; fi
exec "$@""#;

/// A listener's namespace and `n` actor hosts', each joined to the
/// listener's by its own veth pair and subnet; removed on drop.
pub struct Hosts {
    pub tag: String,
    /// The listener's address as host i reaches it.
    pub listener_ip: Vec<String>,
    pub dir: PathBuf,
}

impl Hosts {
    pub fn new(n: usize) -> Hosts {
        let k = NEXT.fetch_add(1, Ordering::SeqCst);
        let tag = format!("sf{}x{k}", std::process::id() % 100_000);
        let l = format!("{tag}l");
        sh(&format!("ip netns add {l} && ip -n {l} link set lo up"));
        let mut listener_ip = Vec::new();
        for i in 0..n {
            let h = format!("{tag}h{i}");
            let net = 10 + (k as usize * 8 + i) % 240;
            sh(&format!(
                "ip netns add {h} && ip -n {h} link set lo up && \
                 ip link add {tag}a{i} type veth peer name {tag}b{i} && \
                 ip link set {tag}a{i} netns {l} && ip link set {tag}b{i} netns {h} && \
                 ip -n {l} addr add 10.{net}.77.1/24 dev {tag}a{i} && ip -n {l} link set {tag}a{i} up && \
                 ip -n {h} addr add 10.{net}.77.2/24 dev {tag}b{i} && ip -n {h} link set {tag}b{i} up"
            ));
            listener_ip.push(format!("10.{net}.77.1"));
        }
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(&tag);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Hosts {
            tag,
            listener_ip,
            dir,
        }
    }

    pub fn listener_ns(&self) -> String {
        format!("{}l", self.tag)
    }

    pub fn host_ns(&self, i: usize) -> String {
        format!("{}h{i}", self.tag)
    }

    pub fn secret(&self) -> PathBuf {
        self.dir.join("run.secret")
    }

    /// `args` run "on" namespace `ns`: private /dev/shm and /tmp. A
    /// checkout under /tmp (its models, its Python venv) stays in view, as
    /// a shared home would on real hosts: it holds no shared memory.
    pub fn on(&self, ns: &str, program: &Path, args: &[String]) -> Command {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let root = root.canonicalize().unwrap();
        let keep = if root.starts_with("/tmp") {
            root.display().to_string()
        } else {
            String::new()
        };
        let mut c = Command::new("ip");
        c.args([
            "netns",
            "exec",
            ns,
            "unshare",
            "--mount",
            "--propagation",
            "private",
        ])
        .args(["sh", "-c"])
        .arg(ON_HOST)
        .arg("sh")
        .arg(keep)
        .arg(program)
        .args(args);
        c
    }

    /// The listener, started as `program` (skyfleet-hosts, or the
    /// launcher a user types: `skyfleet rollout --listen`).
    pub fn listen_as(&self, program: &str, extra: &[&str]) -> Proc {
        let mut args: Vec<String> = ["rollout", "--listen", "tcp/0.0.0.0:7447", "--json"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        args.extend(["--secret-file".into(), self.secret().display().to_string()]);
        args.extend(extra.iter().map(|s| s.to_string()));
        let cmd = self.on(&self.listener_ns(), &bin_dir().join(program), &args);
        let p = Proc::spawn(cmd, "listener");
        // The secret exists once the listener has started.
        let t0 = Instant::now();
        while !self.secret().exists() {
            assert!(t0.elapsed() < Duration::from_secs(20), "no secret file");
            std::thread::sleep(Duration::from_millis(20));
        }
        p
    }

    pub fn listen(&self, extra: &[&str]) -> Proc {
        self.listen_as("skyfleet-hosts", extra)
    }

    pub fn actor(&self, i: usize, secret: &Path, extra: &[&str]) -> Proc {
        self.actor_as("skyfleet-hosts", i, secret, extra)
    }

    pub fn actor_as(&self, program: &str, i: usize, secret: &Path, extra: &[&str]) -> Proc {
        let mut args: Vec<String> = vec![
            "actor".into(),
            "--connect".into(),
            format!("tcp/{}:7447", self.listener_ip[i]),
            "--secret-file".into(),
            secret.display().to_string(),
            "--name".into(),
            format!("host{i}"),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        let cmd = self.on(&self.host_ns(i), &bin_dir().join(program), &args);
        Proc::spawn(cmd, &format!("host{i}"))
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        // Whatever still runs in a namespace goes with it.
        let _ = Command::new("sh")
            .args([
                "-c",
                &format!(
                    "for ns in $(ip netns list | awk '{{print $1}}' | grep '^{}'); do \
                     ip netns pids $ns | xargs -r kill -9; ip netns del $ns; done",
                    self.tag
                ),
            ])
            .status();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// A process whose stderr is read line by line as it comes (each line
/// with the moment it came), its stdout kept for the end.
pub struct Proc {
    pub child: Child,
    lines: mpsc::Receiver<(Instant, String)>,
    seen: Vec<(Instant, String)>,
}

impl Proc {
    pub fn spawn(mut cmd: Command, who: &str) -> Proc {
        cmd.stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        let mut child = cmd.spawn().unwrap();
        let err = child.stderr.take().unwrap();
        let (tx, rx) = mpsc::channel();
        let who = who.to_string();
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                eprintln!("[{who}] {line}");
                if tx.send((Instant::now(), line)).is_err() {
                    break;
                }
            }
        });
        Proc {
            child,
            lines: rx,
            seen: Vec::new(),
        }
    }

    /// Waits up to `within` for a stderr line holding `needle`; when it came.
    pub fn wait_line(&mut self, needle: &str, within: Duration) -> Option<Instant> {
        if let Some((t, _)) = self.seen.iter().find(|(_, l)| l.contains(needle)) {
            return Some(*t);
        }
        let t0 = Instant::now();
        while t0.elapsed() < within {
            match self.lines.recv_timeout(Duration::from_millis(50)) {
                Ok((t, l)) => {
                    let hit = l.contains(needle);
                    self.seen.push((t, l));
                    if hit {
                        return Some(t);
                    }
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) => return None,
            }
        }
        None
    }

    /// Waits up to `within` for the exit; the output and every stderr line.
    pub fn finish(mut self, within: Duration) -> (Output, String) {
        let t0 = Instant::now();
        while self.child.try_wait().unwrap().is_none() {
            if t0.elapsed() > within {
                let _ = self.child.kill();
                panic!("still running after {within:?}");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let out = self.child.wait_with_output().unwrap();
        while let Ok(l) = self.lines.recv_timeout(Duration::from_millis(200)) {
            self.seen.push(l);
        }
        let err = self
            .seen
            .iter()
            .map(|(_, l)| l.as_str())
            .collect::<Vec<_>>()
            .join("\n");
        (out, err)
    }
}

impl Hosts {
    /// The pids in namespace `ns`.
    pub fn pids(&self, ns: &str) -> Vec<i32> {
        let out = Command::new("ip")
            .args(["netns", "pids", ns])
            .output()
            .unwrap();
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter_map(|l| l.trim().parse::<i32>().ok())
            .collect()
    }

    /// Waits up to 5 s for namespace `ns` to hold no process.
    pub fn assert_empty(&self, ns: &str) {
        let t0 = Instant::now();
        while !self.pids(ns).is_empty() {
            assert!(
                t0.elapsed() < Duration::from_secs(5),
                "{ns} left {:?}",
                self.pids(ns)
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

/// Waits for `p` to name a fault (a stderr line holding `needle`) within
/// 5 s of `at`.
pub fn assert_named_within_5_s(p: &mut Proc, needle: &str, at: Instant) {
    let named = p
        .wait_line(needle, Duration::from_secs(10))
        .unwrap_or_else(|| panic!("no line `{needle}`"));
    assert!(
        named.duration_since(at) < Duration::from_secs(5),
        "named after {:?}",
        named.duration_since(at)
    );
}
