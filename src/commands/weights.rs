//! `skyfleet init-weights` and `seal-weights`: weights files made or mended.

use crate::error::CommandError;
use clap::Args;
use std::path::PathBuf;

#[derive(Args)]
pub struct InitWeightsArgs {
    /// The network.
    #[arg(long, value_enum)]
    pub policy: policy::Architecture,
    #[arg(long, default_value_t = 0)]
    pub init_seed: u64,
    #[arg(long)]
    pub out: PathBuf,
}

pub fn init(args: &InitWeightsArgs) -> Result<(), CommandError> {
    let arch = args.policy;
    let net = policy::NetPolicy::new(arch, None, policy::cpu(), args.init_seed)?;
    policy::save_weights(&net.net, &args.out)?;
    println!(
        "wrote {} ({}, init seed {})",
        args.out.display(),
        args.policy,
        args.init_seed
    );
    Ok(())
}

#[derive(Args)]
pub struct SealWeightsArgs {
    /// The network the file holds.
    #[arg(long, value_enum)]
    pub policy: policy::Architecture,
    /// The file, sealed in place.
    pub file: PathBuf,
}

pub fn seal(args: &SealWeightsArgs) -> Result<(), CommandError> {
    let device = policy::cpu();
    let net = policy::PolicyNet::new(args.policy, &device);
    policy::seal_legacy_weights(net, &args.file)?;
    println!("sealed {} ({})", args.file.display(), args.policy);
    Ok(())
}
