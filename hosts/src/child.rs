//! Children of a host process: they die with it and are stopped in two steps.

use std::process::{Child, Command};
use std::time::{Duration, Instant};

/// Asks a child to stop (SIGTERM: a rollout stops its daemon and agents
/// then), and kills it after 3 s.
pub fn stop(child: &mut Child) {
    // SAFETY: kill(2) on our own child, not yet reaped.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(3) {
        if matches!(child.try_wait(), Ok(Some(_))) {
            return;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = child.kill();
    let _ = child.wait();
}

/// The kernel sends the child SIGTERM when this process dies (SIGKILL
/// included): a killed host process leaves nothing of its own playing.
pub fn dies_with_this_process(cmd: &mut Command) {
    use std::os::unix::process::CommandExt;
    let parent = std::process::id() as i32;
    // SAFETY: prctl, getppid and raise are async-signal-safe; nothing else
    // runs between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            if libc::getppid() != parent {
                libc::raise(libc::SIGTERM);
            }
            Ok(())
        });
    }
}
