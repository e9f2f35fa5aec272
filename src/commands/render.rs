//! `skyfleet render`: a recorded (or freshly played) episode as a frame,
//! an animated GIF or numbered frames.

use super::{load, progress_bar};
use crate::error::CommandError;
use crate::render;
use clap::Args;
use policy::{NetArgs, PolicyName};
use std::path::PathBuf;
use world::cli::WorldChoice;

#[derive(Args)]
pub struct RenderArgs {
    /// A replay file (`eval --record`, `rollout --record`); the world, seed
    /// and policy are the recorded ones.
    #[arg(long, conflicts_with_all = ["preset", "config", "policy", "seed", "weights", "init_seed", "device"])]
    pub replay: Option<PathBuf>,
    /// Otherwise an episode is played now: a preset ...
    #[arg(long, conflicts_with = "config")]
    pub preset: Option<String>,
    /// ... or a TOML world config.
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[command(flatten)]
    pub net: NetArgs,
    #[arg(long, value_enum)]
    pub policy: Option<PolicyName>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// The episode (of the replay, or to play).
    #[arg(long, default_value_t = 0)]
    pub episode: u64,
    /// Draw one frame: the first active timestep at or after this dt
    /// (`--out` .svg or .png). Without it, the whole episode.
    #[arg(long)]
    pub time: Option<u32>,
    /// A frame every this many active timesteps (the last is always drawn).
    #[arg(long, default_value_t = 1, conflicts_with = "time")]
    pub every: usize,
    /// The file: .svg or .png (with --time), .gif (the episode, animated).
    #[arg(long, required_unless_present = "frames")]
    pub out: Option<PathBuf>,
    /// The episode as numbered frames in this directory, instead of --out.
    #[arg(long, conflicts_with_all = ["out", "time"])]
    pub frames: Option<PathBuf>,
    /// The frames' format with --frames: svg | png (default png).
    #[arg(long)]
    pub format: Option<String>,
    /// Print what was drawn as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// The replay to draw: the file, or one episode played now and kept in memory.
pub fn replay_for(args: &RenderArgs) -> Result<world::replay::Replay, CommandError> {
    if let Some(path) = &args.replay {
        return Ok(world::replay::Replay::read(path)?);
    }
    let choice = WorldChoice {
        preset: args.preset.clone(),
        config: args.config.clone(),
    };
    if choice.preset.is_none() && choice.config.is_none() {
        return Err("render needs --replay FILE, or --preset / --config to play an episode".into());
    }
    let cfg = load(&choice)?;
    let policy = args.policy.unwrap_or(PolicyName::Greedy);
    let seed = args.seed.unwrap_or(0);
    let mut controller = args.net.controller(policy)?;
    let mut replay = world::replay::Replay::new(&cfg, seed, policy.name());
    let mut runner = world::Runner::new(&cfg, seed);
    runner.recorder = Some(Default::default());
    runner.play(&mut controller, args.episode);
    replay.episodes = runner.recorder.take().expect("recording").done;
    Ok(replay)
}

pub fn run(args: &RenderArgs) -> Result<(), CommandError> {
    if args.format.is_some() && args.frames.is_none() {
        return Err(
            "--format names the format of --frames DIR; --out takes it from its extension".into(),
        );
    }
    let replay = replay_for(args)?;
    // Played through once first: a replay that diverges draws nothing.
    replay.play(args.episode, |_| Ok(()))?;
    let who = replay.policy.clone();
    let steps = replay.episode(args.episode)?.steps.len();
    let (written, drawn, frames) = if let Some(t) = args.time {
        let out = args.out.as_ref().expect("clap requires --out with --time");
        let mut drawn = None;
        replay.play(args.episode, |w| {
            if drawn.is_none() && (w.time() >= t || w.is_done()) {
                drawn = Some(render::frame(w, &render::caption(w, &who), out)?);
            }
            Ok(())
        })?;
        (out.clone(), drawn, 1)
    } else {
        let every = args.every.max(1);
        let total = (steps + 1).div_ceil(every) + usize::from(steps % every != 0);
        let bar = progress_bar(total as u64, "frames", args.json);
        let tick = || bar.inc(1);
        let (out, n) = match (&args.frames, &args.out) {
            (Some(dir), _) => (
                dir,
                render::write_frames(
                    &replay,
                    args.episode,
                    every,
                    dir,
                    args.format.as_deref().unwrap_or("png"),
                    tick,
                )?,
            ),
            (None, Some(out)) if render::extension(out) == "gif" => (
                out,
                render::animate_gif(&replay, args.episode, every, out, tick)?,
            ),
            (None, Some(out)) => {
                return Err(refused!(
                    "{}: a whole episode is drawn as .gif or with --frames DIR; one frame needs --time",
                    out.display()
                ));
            }
            (None, None) => unreachable!("clap requires --out or --frames"),
        };
        bar.finish_and_clear();
        (out.clone(), None, n)
    };
    if args.json {
        let v = serde_json::json!({
            "out": written, "episode": args.episode, "frames": frames,
            "steps": steps, "drawn": drawn,
        });
        println!("{v}");
    } else {
        println!(
            "wrote {} ({frames} frame{})",
            written.display(),
            if frames == 1 { "" } else { "s" }
        );
    }
    Ok(())
}
