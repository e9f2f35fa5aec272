//! Runs across hosts: `skyfleet rollout --listen` and `skyfleet actor`
//! hand over to skyfleet-hosts (hosts/), the one binary that links Zenoh.

use super::rollout::RolloutArgs;
use crate::error::CommandError;
use clap::Args;
use std::os::unix::process::CommandExt;
use std::process::Command;

#[derive(Args)]
pub struct HostsArgs {
    /// skyfleet-hosts' own flags for this command (`actor --connect
    /// ENDPOINT --secret-file F [--envs N] [--workers W]`; `agent-host
    /// --listen ENDPOINT --secret-file F -- AGENT CMD`); `-- --help` lists them.
    #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
    pub args: Vec<String>,
}

/// skyfleet-hosts beside this binary, or how to build it.
pub(crate) fn hosts_binary() -> Result<std::path::PathBuf, CommandError> {
    crate::rollout::binary("skyfleet-hosts").map_err(|_| {
        refused!(
            "skyfleet-hosts is not built beside skyfleet: runs across hosts need it \
             (cargo build --release --manifest-path hosts/Cargo.toml; docs/DISTRIBUTED.md)"
        )
    })
}

/// Becomes `cmd` (exec): its exit status is this command's.
fn become_(mut cmd: Command) -> Result<(), CommandError> {
    let program = std::path::PathBuf::from(cmd.get_program());
    let err = cmd.exec();
    Err(crate::error::io("starting", &program)(err))
}

/// `skyfleet actor ...`: this host plays parts of a run whose listener
/// is elsewhere.
pub fn actor(args: &HostsArgs) -> Result<(), CommandError> {
    let mut cmd = Command::new(hosts_binary()?);
    cmd.arg("actor").args(&args.args);
    become_(cmd)
}

/// `skyfleet agent-host ...`: this host plays the shards of runs whose
/// daemons are elsewhere.
pub fn agent_host(args: &HostsArgs) -> Result<(), CommandError> {
    let mut cmd = Command::new(hosts_binary()?);
    cmd.arg("agent-host").args(&args.args);
    become_(cmd)
}

/// `skyfleet rollout --remote-agent`: the agent command that carries each
/// shard to the agent host.
pub fn export_cmd(endpoint: &str, secret: &std::path::Path) -> Result<String, CommandError> {
    let quote = |s: &str| format!("'{}'", s.replace('\'', "'\\''"));
    Ok(format!(
        "{} export-shard --connect {} --secret-file {}",
        quote(&hosts_binary()?.display().to_string()),
        quote(endpoint),
        quote(&secret.display().to_string())
    ))
}

/// `skyfleet rollout --listen`: skyfleet-hosts shares the episodes among
/// the actor hosts; each plays its part with this command's flags.
pub fn listen(args: &RolloutArgs, endpoint: &str) -> Result<(), CommandError> {
    if args.agent_cmd.is_some() || args.record.is_some() || args.episode_log.is_some() {
        return Err(refused!(
            "--listen shares a rollout among hosts: --agent-cmd, --record and --episode-log belong to each host's own rollout"
        ));
    }
    // A bad policy or weights file is refused here, before any host joins.
    args.net.controller(args.policy)?;
    let mut cmd = Command::new(hosts_binary()?);
    cmd.args(["rollout", "--listen", endpoint])
        .args(args.world.as_args())
        .args(["--policy", args.policy.name()])
        .args(args.net.as_args())
        .args(["--episodes", &args.episodes.to_string()])
        .args(["--seed", &args.seed.to_string()])
        .args(["--first-episode", &args.first_episode.to_string()])
        .args(["--action-timeout-ms", &args.action_timeout_ms.to_string()]);
    if let Some(f) = &args.secret_file {
        cmd.arg("--secret-file").arg(f);
    }
    if let Some(n) = args.part {
        cmd.args(["--part", &n.to_string()]);
    }
    if let Some(ms) = args.stall_timeout_ms {
        cmd.args(["--stall-timeout-ms", &ms.to_string()]);
    }
    if args.json {
        cmd.arg("--json");
    }
    become_(cmd)
}
