//! The learner binary's sign of life for its launcher: a line `alive` on
//! stdout, at most once a second, from every loop that can run long (the
//! collection, each minibatch, each evaluation episode). The launcher
//! takes a learner silent for `--learner-timeout-s` for hung; a progress
//! line comes only once an update, which may legitimately take longer.
//! Off unless the binary turns it on (tests and libraries print nothing).

use std::io::Write;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

static ON: AtomicBool = AtomicBool::new(false);
/// Milliseconds since `EPOCH` before which no line is due.
static DUE_MS: AtomicU64 = AtomicU64::new(0);
static EPOCH: OnceLock<Instant> = OnceLock::new();

/// Turns the `alive` lines on (the learner binary, once).
pub fn enable() {
    EPOCH.get_or_init(Instant::now);
    ON.store(true, Ordering::Relaxed);
}

/// Prints `alive` if the last line is a second old.
pub fn beat() {
    if !ON.load(Ordering::Relaxed) {
        return;
    }
    let ms = EPOCH.get_or_init(Instant::now).elapsed().as_millis() as u64;
    let due = DUE_MS.load(Ordering::Relaxed);
    if ms >= due
        && DUE_MS
            .compare_exchange(due, ms + 1000, Ordering::Relaxed, Ordering::Relaxed)
            .is_ok()
    {
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "alive").and_then(|_| out.flush());
    }
}
