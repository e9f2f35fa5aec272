//! agent-worker: will read its shard's observations from shared memory, run a
//! policy in batches and send actions back (issue 4; learned policies, issue
//! 3). Until then it refuses to run rather than pretend.

fn main() -> std::process::ExitCode {
    eprintln!(
        "agent-worker: the shared-memory rollout path is not built yet (issue 4); \
         use `skyfleet eval` for in-process episodes"
    );
    std::process::ExitCode::from(2)
}
