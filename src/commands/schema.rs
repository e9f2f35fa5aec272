//! `skyfleet schema`: the wire schema, and a world's block layout.

use super::load;
use crate::error::CommandError;
use world::cli::WorldChoice;

#[derive(clap::Args)]
pub struct SchemaArgs {
    /// The world whose block layout to print: a named preset.
    #[arg(long, required_unless_present_any = ["config", "python"], conflicts_with_all = ["config", "python"])]
    pub preset: Option<String>,
    /// ... or a TOML config file.
    #[arg(long, conflicts_with = "python")]
    pub config: Option<std::path::PathBuf>,
    /// Print the Python package's wire module (python/skyfleet/_schema.py)
    /// as shm-schemas generates it, instead of a world's layout.
    #[arg(long)]
    pub python: bool,
}

pub fn run(args: &SchemaArgs) -> Result<(), CommandError> {
    if args.python {
        print!("{}", shm_schemas::python::module());
        return Ok(());
    }
    let world = WorldChoice {
        preset: args.preset.clone(),
        config: args.config.clone(),
    };
    let cfg = load(&world)?;
    let layout = world::observation::layout_for(&cfg);
    println!("schema_version {}", shm_schemas::SCHEMA_VERSION);
    println!("layout_hash    {:#018x}", shm_schemas::LAYOUT_HASH);
    let c = layout.capacity;
    println!(
        "capacity       vehicles {} depots {} payloads {}",
        c.vehicles, c.depots, c.payloads
    );
    println!(
        "block          {} bytes ({} u64 words)",
        layout.total_bytes,
        layout.words()
    );
    for (name, s) in layout.sections() {
        println!("  {name:<17} offset {:>6}  bytes {:>6}", s.offset, s.len);
    }
    Ok(())
}
