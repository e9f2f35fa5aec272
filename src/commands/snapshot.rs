//! `skyfleet snapshot`: the world at one active timestep, drawn.

use super::load;
use crate::render;
use clap::Args;
use policy::PolicyName;
use std::path::PathBuf;
use world::cli::WorldChoice;

#[derive(Args)]
pub struct SnapshotArgs {
    #[command(flatten)]
    pub world: WorldChoice,
    /// Who plays up to the snapshot.
    #[arg(long, value_enum, default_value = "greedy")]
    pub policy: PolicyName,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 0)]
    pub episode: u64,
    /// The first active timestep at or after this dt is drawn.
    #[arg(long, default_value_t = 0)]
    pub time: u32,
    /// Draw this saved world state (`env-daemon --snapshot-dir`'s
    /// world-W.json) instead of playing up to --time.
    #[arg(long, conflicts_with_all = ["episode", "time"])]
    pub state: Option<PathBuf>,
    #[arg(long, default_value = "world.svg")]
    pub out: PathBuf,
}

pub fn run(args: &SnapshotArgs) -> Result<(), String> {
    let cfg = load(&args.world)?;
    if let Some(path) = &args.state {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("reading {}: {e}", path.display()))?;
        let snap: world::world::WorldSnapshot = serde_json::from_str(&text)
            .map_err(|e| format!("{} is not a world state: {e}", path.display()))?;
        let w = world::World::restore(cfg, snap).map_err(|e| format!("{}: {e}", path.display()))?;
        let s = w.stats();
        let title = format!(
            "episode {} t = {}  requests {}  delivered {}  fleet reward {:.1}",
            w.episode(),
            w.time(),
            s.requests,
            s.delivered,
            s.fleet_reward
        );
        render::frame(&w, &title, &args.out)?;
        println!("wrote {}", args.out.display());
        return Ok(());
    }
    let mut controller = args.policy.controller(None, "cpu", 0)?;
    let mut runner = world::Runner::new(&cfg, args.seed);
    if !runner.play_until(&mut controller, args.episode, args.time) {
        return Err(format!(
            "episode {} ended at t = {} before t = {}",
            args.episode,
            runner.world.stats().end_time,
            args.time
        ));
    }
    let w = &runner.world;
    let s = w.stats();
    let title = format!(
        "episode {} t = {}  requests {}  delivered {}  fleet reward {:.1}  ({})",
        args.episode,
        w.time(),
        s.requests,
        s.delivered,
        s.fleet_reward,
        args.policy
    );
    render::frame(w, &title, &args.out)?;
    println!("wrote {}", args.out.display());
    Ok(())
}
