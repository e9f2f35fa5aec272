//! `skyfleet snapshot`: the world at one active timestep, drawn.

use super::load;
use crate::error::CommandError;
use crate::render;
use clap::Args;
use policy::PolicyName;
use std::path::{Path, PathBuf};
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
    /// Draw many saved states with one process: read `STATE<TAB>OUT` lines
    /// on stdin, answer each with `ok OUT` or `error WHY` on stdout (the
    /// Python env's `render()`, which would otherwise start a process a frame).
    #[arg(long, conflicts_with_all = ["state", "episode", "time"])]
    pub serve: bool,
}

/// A saved world state (`env-daemon --snapshot-dir`'s world-W.json), drawn.
fn draw_state(
    cfg: &world::Config,
    path: &std::path::Path,
    out: &std::path::Path,
) -> Result<(), CommandError> {
    let text = std::fs::read_to_string(path).map_err(crate::error::io("reading", path))?;
    let snap: world::world::WorldSnapshot =
        serde_json::from_str(&text).map_err(crate::error::parse(path, "not a world state"))?;
    let w = world::World::restore(cfg.clone(), snap).map_err(crate::error::parse(path, ""))?;
    let s = w.stats();
    let title = format!(
        "episode {} t = {}  requests {}  delivered {}  fleet reward {:.1}",
        w.episode(),
        w.time(),
        s.requests,
        s.delivered,
        s.fleet_reward
    );
    render::frame(&w, &title, out).map(|_| ())
}

/// `--serve`: one request a line until stdin ends; a bad request is
/// answered with its error and the next one is read.
fn serve(cfg: &world::Config) -> Result<(), CommandError> {
    use std::io::{BufRead, Write};
    let mut stdout = std::io::stdout().lock();
    for line in std::io::stdin().lock().lines() {
        let line = line.map_err(crate::error::io("reading", Path::new("stdin")))?;
        let answer = match line.split_once('\t') {
            Some((state, out)) => match draw_state(cfg, state.as_ref(), out.as_ref()) {
                Ok(()) => format!("ok {out}"),
                Err(e) => format!("error {}", e.to_string().replace('\n', " ")),
            },
            None => "error a request is STATE<TAB>OUT".to_string(),
        };
        writeln!(stdout, "{answer}")
            .and_then(|_| stdout.flush())
            .map_err(crate::error::io("writing", Path::new("stdout")))?;
    }
    Ok(())
}

pub fn run(args: &SnapshotArgs) -> Result<(), CommandError> {
    let cfg = load(&args.world)?;
    if args.serve {
        return serve(&cfg);
    }
    if let Some(path) = &args.state {
        draw_state(&cfg, path, &args.out)?;
        println!("wrote {}", args.out.display());
        return Ok(());
    }
    let mut controller = args
        .policy
        .controller(None, "cpu", 0, policy::ActionRule::Sample)?;
    let mut runner = world::Runner::new(&cfg, args.seed);
    if !runner.play_until(&mut controller, args.episode, args.time) {
        return Err(refused!(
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
