//! env-daemon: will advance many worlds and publish each deciding vehicle's
//! HIG over iceoryx2 shared memory (issue 4). The world it runs is the
//! `world` crate; until the shared-memory path lands this binary refuses to
//! run rather than pretend.

fn main() -> std::process::ExitCode {
    eprintln!(
        "env-daemon: the shared-memory rollout path is not built yet (issue 4); \
         use `skyfleet eval` for in-process episodes"
    );
    std::process::ExitCode::from(2)
}
