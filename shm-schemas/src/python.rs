//! The wire facts as a Python module (`python/skyfleet/_schema.py`),
//! generated from this crate (`skyfleet schema --python`) so that the Python
//! package cannot drift from the Rust definitions: a test here fails when
//! the committed module is not what this crate generates.
//!
//! The observation sections come from the layout description (the text the
//! layout hash is taken over), the records from their `FIELDS`, the rest
//! from the constants themselves.

use crate::layout::LAYOUT_DESCRIPTION;
use crate::training::{EPISODE_END_WORDS, EpisodeEnd};
use crate::{
    ActionRecord, FLAG_BOUNDARY, FLAG_MASK_FALLBACK, LAYOUT_HASH, ObsHeader, SCHEMA_VERSION,
};
use crate::{norm, private, run, transport};
use std::fmt::Write as _;

/// Where the generated module lives, from the repository root.
pub const MODULE_PATH: &str = "python/skyfleet/_schema.py";

/// numpy's little-endian type code for a Rust scalar type name.
fn numpy_type(rust: &str) -> &'static str {
    match rust {
        "u8" => "u1",
        "u16" => "<u2",
        "u32" => "<u4",
        "u64" => "<u8",
        "f32" => "<f4",
        other => panic!("no numpy type for the wire type {other}"),
    }
}

/// One section of the description: its name, Rust element type, and shape
/// as Python expressions over `cap_v`, `cap_d`, `cap_p`.
#[derive(Debug, PartialEq)]
pub(crate) struct SectionSpec {
    pub name: String,
    pub element: String,
    pub shape: Vec<String>,
}

/// The sections line of the layout description, parsed: "name type[a][b]"
/// or "name (u16,u16)[a]" (an edge: a trailing dimension of 2).
pub(crate) fn sections() -> Vec<SectionSpec> {
    let line = LAYOUT_DESCRIPTION
        .lines()
        .find_map(|l| l.strip_prefix("sections (8-aligned, in order): "))
        .expect("the layout description has a sections line");
    let mut out = Vec::new();
    let mut rest = line;
    while !rest.is_empty() {
        let (name, after) = rest.split_once(' ').expect("a section is 'name type[..]'");
        let (element, mut dims, edge) = if let Some(after) = after.strip_prefix("(u16,u16)") {
            ("u16".to_string(), after, true)
        } else {
            let at = after.find('[').expect("a section has dimensions");
            (after[..at].to_string(), &after[at..], false)
        };
        let mut shape = Vec::new();
        while let Some(d) = dims.strip_prefix('[') {
            let close = d.find(']').expect("a dimension closes");
            shape.push(d[..close].replace('*', " * "));
            dims = &d[close + 1..];
        }
        if edge {
            shape.push("2".to_string());
        }
        out.push(SectionSpec {
            name: name.to_string(),
            element,
            shape,
        });
        rest = dims.trim_start_matches(", ");
    }
    out
}

fn record(out: &mut String, name: &str, fields: &[(&str, &str, usize)], size: usize) {
    writeln!(
        out,
        "# (name, numpy type, byte offset); {size} bytes in all."
    )
    .unwrap();
    writeln!(out, "{name} = [").unwrap();
    for (field, ty, offset) in fields {
        writeln!(out, "    ({field:?}, {:?}, {offset}),", numpy_type(ty)).unwrap();
    }
    writeln!(out, "]").unwrap();
    writeln!(out, "{name}_BYTES = {size}").unwrap();
}

/// The module's text.
pub fn module() -> String {
    let mut out = String::new();
    let w = &mut out;
    writeln!(
        w,
        "\"\"\"The wire facts of docs/protocol.md, generated from the Rust crate"
    )
    .unwrap();
    writeln!(
        w,
        "shm-schemas by `skyfleet schema --python`: do not edit. A test of"
    )
    .unwrap();
    writeln!(
        w,
        "shm-schemas fails when this file is not what the crate generates.\"\"\""
    )
    .unwrap();
    writeln!(w).unwrap();
    writeln!(w, "SCHEMA_VERSION = {SCHEMA_VERSION}").unwrap();
    writeln!(w, "LAYOUT_HASH = {LAYOUT_HASH:#018X}").unwrap();
    writeln!(w).unwrap();
    writeln!(
        w,
        "# The observation block: this header, then the sections, each"
    )
    .unwrap();
    writeln!(
        w,
        "# 8-aligned, in this order; shapes over the run's capacities."
    )
    .unwrap();
    record(w, "HEADER", ObsHeader::FIELDS, size_of::<ObsHeader>());
    writeln!(
        w,
        "# (name, numpy type, shape as a function of (cap_v, cap_d, cap_p))"
    )
    .unwrap();
    writeln!(w, "SECTIONS = [").unwrap();
    for s in sections() {
        let shape = s.shape.join(", ");
        let comma = if s.shape.len() == 1 { "," } else { "" };
        writeln!(
            w,
            "    ({:?}, {:?}, lambda cap_v, cap_d, cap_p: ({shape}{comma})),",
            s.name,
            numpy_type(&s.element)
        )
        .unwrap();
    }
    writeln!(w, "]").unwrap();
    writeln!(w, "FLAG_MASK_FALLBACK = {FLAG_MASK_FALLBACK}").unwrap();
    writeln!(w, "FLAG_BOUNDARY = {FLAG_BOUNDARY}").unwrap();
    writeln!(
        w,
        "# Capacities and payload sizes are divided by this in the features."
    )
    .unwrap();
    writeln!(w, "NORM_CAPACITY = {:?}", norm::CAPACITY).unwrap();
    writeln!(w).unwrap();
    record(
        w,
        "ACTION_RECORD",
        ActionRecord::FIELDS,
        size_of::<ActionRecord>(),
    );
    writeln!(w, "ACTION_WORDS = {}", run::ACTION_WORDS).unwrap();
    record(
        w,
        "EPISODE_END",
        EpisodeEnd::FIELDS,
        size_of::<EpisodeEnd>(),
    );
    writeln!(w, "EPISODE_END_WORDS = {EPISODE_END_WORDS}").unwrap();
    writeln!(w).unwrap();
    writeln!(
        w,
        "# Services and nodes: `{{run}}` the run id, `{{shard}}` the shard."
    )
    .unwrap();
    for (name, template) in run::NAME_TEMPLATES {
        writeln!(w, "{name} = {template:?}").unwrap();
    }
    writeln!(w, "EVENT_OBS_READY = {}", run::EVENT_OBS_READY).unwrap();
    writeln!(w, "EVENT_STOP = {}", run::EVENT_STOP).unwrap();
    writeln!(w, "EVENT_ACTIONS_READY = {}", run::EVENT_ACTIONS_READY).unwrap();
    writeln!(w, "# Batches a batched run's agent may hold unread.").unwrap();
    writeln!(
        w,
        "BATCHED_OBS_BORROWED = {}",
        transport::BATCHED_OBS_BORROWED
    )
    .unwrap();
    writeln!(w, "RUN_TOKEN_ENV = {:?}", run::RUN_TOKEN_ENV).unwrap();
    writeln!(
        w,
        "# The most shards (agent processes) and worlds a run may have."
    )
    .unwrap();
    writeln!(w, "MAX_SHARDS = {}", run::MAX_SHARDS).unwrap();
    writeln!(w, "MAX_WORLDS = {}", run::MAX_WORLDS).unwrap();
    writeln!(
        w,
        "# The longest a process polls before it sleeps (microseconds)."
    )
    .unwrap();
    writeln!(w, "MAX_SPIN_US = {}", run::MAX_SPIN_US).unwrap();
    writeln!(w).unwrap();
    writeln!(w, "# Liveness (milliseconds).").unwrap();
    writeln!(w, "HEARTBEAT_MS = {}", run::HEARTBEAT_MS).unwrap();
    writeln!(w, "DAEMON_SILENCE_MS = {}", run::DAEMON_SILENCE_MS).unwrap();
    writeln!(w, "WATCHER_HELD_MS = {}", run::WATCHER_HELD_MS).unwrap();
    writeln!(w, "HELLO_TIMEOUT_MS = {}", run::HELLO_TIMEOUT_MS).unwrap();
    writeln!(w, "STOP_GRACE_MS = {}", run::STOP_GRACE_MS).unwrap();
    writeln!(w).unwrap();
    writeln!(
        w,
        "# This user's own iceoryx2 (docs/protocol.md, \"Isolation\")."
    )
    .unwrap();
    writeln!(w, "RUNTIME_DIR_ENV = {:?}", private::RUNTIME_DIR_ENV).unwrap();
    writeln!(w, "PREFIX_FILE = {:?}", private::PREFIX_FILE).unwrap();
    writeln!(w, "SHM_DIR = {:?}", private::SHM_DIR).unwrap();
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ObsCapacity, ObsLayout};

    #[test]
    fn the_committed_python_module_is_what_this_crate_generates() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("..")
            .join(MODULE_PATH);
        if std::env::var_os("SKYFLEET_BLESS").is_some() {
            std::fs::write(&path, module()).unwrap();
        }
        let committed = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            committed == module(),
            "{} is not what shm-schemas generates: run \
             `cargo run --release -- schema --python > {MODULE_PATH}` (or this test \
             with SKYFLEET_BLESS=1)",
            path.display()
        );
    }

    #[test]
    fn the_header_description_is_the_header_struct() {
        let line = LAYOUT_DESCRIPTION
            .lines()
            .find_map(|l| l.strip_prefix("header: "))
            .unwrap();
        let described: Vec<(&str, &str)> = line
            .split(", ")
            .map(|f| f.split_once(' ').unwrap())
            .collect();
        let fields: Vec<(&str, &str)> = ObsHeader::FIELDS.iter().map(|f| (f.0, f.1)).collect();
        assert_eq!(described, fields);
    }

    #[test]
    fn the_parsed_sections_lie_where_the_layout_puts_them() {
        let cap = ObsCapacity {
            vehicles: 5,
            depots: 10,
            payloads: 25,
        };
        let layout = ObsLayout::new(cap);
        let want = layout.sections();
        let specs = sections();
        assert_eq!(specs.len(), want.len());
        let mut at = size_of::<ObsHeader>().next_multiple_of(8);
        for (s, (name, w)) in specs.iter().zip(want) {
            assert_eq!(s.name, name);
            let elems: usize = s
                .shape
                .iter()
                .map(|d| {
                    d.split(" * ")
                        .map(|f| match f {
                            "cap_v" => 5,
                            "cap_d" => 10,
                            "cap_p" => 25,
                            n => n.parse::<usize>().unwrap(),
                        })
                        .product::<usize>()
                })
                .product();
            let bytes = elems
                * match s.element.as_str() {
                    "u8" => 1,
                    "u16" => 2,
                    _ => 4,
                };
            assert_eq!((at, bytes), (w.offset, w.len), "{}", s.name);
            at = (at + bytes).next_multiple_of(8);
        }
        assert_eq!(at, layout.total_bytes);
    }

    #[test]
    fn records_list_every_byte() {
        for (fields, size) in [
            (ActionRecord::FIELDS, size_of::<ActionRecord>()),
            (EpisodeEnd::FIELDS, size_of::<EpisodeEnd>()),
            (ObsHeader::FIELDS, size_of::<ObsHeader>()),
        ] {
            let mut at = 0;
            for (name, ty, offset) in fields {
                assert_eq!(*offset, at, "{name}: no padding before it");
                at += match *ty {
                    "u8" => 1,
                    "u16" => 2,
                    "u32" | "f32" => 4,
                    _ => 8,
                };
            }
            assert_eq!(at, size);
        }
    }
}
