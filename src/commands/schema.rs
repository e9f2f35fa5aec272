//! `skyfleet schema`: the wire schema, and a world's block layout.

use super::{WorldArgs, load};

pub fn run(args: &WorldArgs) -> Result<(), String> {
    let cfg = load(&args.world)?;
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
    let sections = [
        ("vehicle_features", layout.vehicle_features),
        ("vehicle_ids", layout.vehicle_ids),
        ("depot_features", layout.depot_features),
        ("depot_in_view", layout.depot_in_view),
        ("action_mask", layout.action_mask),
        ("payload_features", layout.payload_features),
        ("payload_ids", layout.payload_ids),
        ("communicates", layout.communicates),
        ("visits", layout.visits),
        ("has", layout.has),
        ("assigned_to", layout.assigned_to),
        ("depends", layout.depends),
    ];
    for (name, s) in sections {
        println!("  {name:<17} offset {:>6}  bytes {:>6}", s.offset, s.len);
    }
    Ok(())
}
