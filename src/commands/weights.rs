//! `skyfleet init-weights`, `seal-weights` and `weights-digest`: weights
//! files made, mended or compared.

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

#[derive(Args)]
pub struct DigestWeightsArgs {
    /// The network the files hold.
    #[arg(long, value_enum)]
    pub policy: policy::Architecture,
    /// The files.
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
}

/// A CRC-32 of each file's parameters, in the network's order: two files
/// with the same digest hold the same network (a file's bytes also carry
/// burn's random tensor ids, so they differ between equal networks).
pub fn digest(args: &DigestWeightsArgs) -> Result<(), CommandError> {
    let device = policy::cpu();
    for file in &args.files {
        let net = policy::load_weights(policy::PolicyNet::new(args.policy, &device), file)?;
        let params = policy::weights::flatten(&net);
        let bytes: Vec<u8> = params.iter().flat_map(|p| p.to_le_bytes()).collect();
        println!(
            "{:08x} {} parameters {}",
            crc32fast::hash(&bytes),
            params.len(),
            file.display()
        );
    }
    Ok(())
}
