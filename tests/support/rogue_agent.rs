//! rogue-agent: agent-worker's own loop, spoiled on purpose, for the
//! daemon's tests (tests/rollout.rs): it sends bad actions, answers late,
//! goes deaf, or claims another layout. A test tool, never shipped (cargo
//! builds it with the tests, not with `cargo build --release`).

use agent_worker::{Tamper, WorkerArgs, serve};
use clap::{Parser, ValueEnum};
use iceoryx2::prelude::*;
use shm_schemas::ActionRecord;
use shm_schemas::run::{Hello, RunMeta};
use shm_schemas::transport;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Misbehave {
    UnknownWorld,
    UnknownVehicle,
    BadDepot,
    Duplicate,
    /// Never answers vehicle 0.
    Silent,
    /// Holds each batch --delay-ms before sending it.
    Late,
    /// Greets, then never reads an observation (alive until stopped).
    Deaf,
}

#[derive(Parser)]
#[command(name = "rogue-agent", about = "agent-worker, misbehaving on purpose")]
struct Args {
    #[command(flatten)]
    worker: WorkerArgs,
    #[arg(long, value_enum)]
    misbehave: Option<Misbehave>,
    /// With --misbehave late: how long to hold each batch.
    #[arg(long, default_value_t = 0)]
    delay_ms: u64,
    /// Greet with this layout hash instead of the real one.
    #[arg(long)]
    layout_hash: Option<u64>,
}

struct Rogue {
    misbehave: Option<Misbehave>,
    delay: Duration,
    layout_hash: Option<u64>,
}

impl Tamper for Rogue {
    fn hello(&mut self, hello: &mut Hello) {
        if let Some(h) = self.layout_hash {
            hello.layout_hash = h;
        }
    }

    fn greeted(
        &mut self,
        node: &Node<transport::Ipc>,
    ) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
        if self.misbehave == Some(Misbehave::Deaf) {
            loop {
                node.wait(Duration::from_millis(100))
                    .map_err(|_| transport::TransportError::Interrupted)?;
            }
        }
        Ok(())
    }

    fn actions(&mut self, records: &mut Vec<ActionRecord>, meta: &RunMeta) {
        let Some(&first) = records.first() else {
            return;
        };
        match self.misbehave {
            Some(Misbehave::UnknownWorld) => records.push(ActionRecord {
                world: meta.worlds + 7,
                ..first
            }),
            Some(Misbehave::UnknownVehicle) => records.push(ActionRecord {
                vehicle: meta.n_vehicles + 3,
                ..first
            }),
            Some(Misbehave::BadDepot) => records[0].depot = meta.n_depots + 1,
            Some(Misbehave::Duplicate) => records.push(first),
            Some(Misbehave::Silent) => records.retain(|r| r.vehicle != 0),
            Some(Misbehave::Late) => std::thread::sleep(self.delay),
            Some(Misbehave::Deaf) | None => {}
        }
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    let mut rogue = Rogue {
        misbehave: args.misbehave,
        delay: Duration::from_millis(args.delay_ms),
        layout_hash: args.layout_hash,
    };
    match serve(&args.worker, &mut rogue) {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("rogue-agent shard {}: {e}", args.worker.shard);
            ExitCode::from(1)
        }
    }
}
