//! agent-worker: runs a policy on one shard of a skyfleet run (see the library).

use agent_worker::{Honest, WorkerArgs, serve};
use clap::Parser;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "agent-worker",
    version,
    about = "Runs a policy on one shard of a skyfleet run"
)]
struct Args {
    #[command(flatten)]
    worker: WorkerArgs,
}

/// burn's CPU backend allocates a buffer for nearly every tensor operation:
/// mimalloc serves those faster than glibc (see docs/PERFORMANCE.md).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> ExitCode {
    let args = Args::parse().worker;
    match serve(&args, &mut Honest) {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("agent-worker shard {}: {e}", args.shard);
            ExitCode::from(1)
        }
    }
}
