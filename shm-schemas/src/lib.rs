//! Every type that crosses skyfleet's shared memory.
//!
//! The observation of one deciding vehicle (its heterogeneous interaction
//! graph, HIG) is one contiguous, 8-byte aligned byte block: a fixed
//! [`ObsHeader`] followed by sections whose lengths follow from an
//! [`ObsCapacity`] (derived once from a run's config, so one sample size
//! serves every world of the run). Nothing in it is a pointer, so the block
//! can live in an iceoryx2 sample and be read in place by any process, in any
//! language. `docs/protocol.md` documents every field.

/// A `#[repr(C)]` wire record whose field names, types and byte offsets are
/// also kept as `FIELDS`: what the Python module ([`python`]) is generated
/// from, so a field added, retyped or moved here reaches Python too.
macro_rules! wire_record {
    ($(#[$meta:meta])* pub struct $name:ident { $($(#[$fmeta:meta])* pub $field:ident : $ty:ident,)* }) => {
        $(#[$meta])*
        pub struct $name { $($(#[$fmeta])* pub $field: $ty,)* }

        impl $name {
            /// Every field as (name, Rust type, byte offset), in order.
            pub const FIELDS: &'static [(&'static str, &'static str, usize)] =
                &[$((stringify!($field), stringify!($ty), std::mem::offset_of!($name, $field)),)*];
        }
    };
}

mod layout;
mod observation;
#[cfg(feature = "transport")]
pub mod private;
#[cfg(feature = "transport")]
pub mod python;
pub mod result;
pub mod run;
pub mod training;
#[cfg(feature = "transport")]
pub mod transport;

pub use layout::{ObsCapacity, ObsLayout, Section};
pub use observation::{
    DEPOT_FEATURES, Edge, FLAG_BOUNDARY, FLAG_MASK_FALLBACK, ObsBuffer, ObsHeader, ObsReader,
    ObsSectionsMut, ObsWriter, PAYLOAD_FEATURES, SchemaError, VEHICLE_FEATURES,
};

/// Bumped whenever any byte of the wire layout or a handshake message
/// changes meaning (3: the hello carries the run token).
pub const SCHEMA_VERSION: u32 = 3;

/// FNV-1a over the textual layout description: a reader built from another
/// description (a field added, reordered or retyped) sees another hash.
pub const LAYOUT_HASH: u64 = fnv1a(layout::LAYOUT_DESCRIPTION.as_bytes());

/// Normalisation constants applied when features are written (see protocol.md).
pub mod norm {
    /// Positions are divided by the service area's side.
    pub const POSITION_DIVISOR_IS_GRID_SIZE: bool = true;
    /// Capacities and payload sizes (1..3) are divided by this.
    pub const CAPACITY: f32 = 3.0;
    /// Arrival rates are divided by this (the largest high-yielding rate).
    pub const RATE: f32 = 0.05;
    /// Expected payload sizes are divided by this.
    pub const ALPHA: f32 = 3.0;
    /// Payoffs are divided by this.
    pub const PAYOFF: f32 = 20.0;
}

/// FNV-1a 64 (the layout hash, the weights checksum).
pub const fn fnv1a(bytes: &[u8]) -> u64 {
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    let mut i = 0;
    while i < bytes.len() {
        hash ^= bytes[i] as u64;
        hash = hash.wrapping_mul(0x0000_0100_0000_01b3);
        i += 1;
    }
    hash
}

wire_record! {
/// One action answering one observation, as an agent sends it back.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ActionRecord {
    /// Copied from the observation's header.
    pub episode: u64,
    pub world: u32,
    pub vehicle: u32,
    /// The vehicle's decision index within the episode (0-based).
    pub decision: u32,
    /// The chosen depot, a global depot id in `0..n_depots`.
    pub depot: u32,
    /// Log-probability of the chosen depot under the acting policy.
    pub log_prob: f32,
    /// The critic's value estimate (0 for policies without one).
    pub value: f32,
    /// Version of the weights that chose (0 for fixed policies).
    pub policy_version: u32,
    pub _reserved: u32,
}
}

impl ActionRecord {
    /// The answer `depot` to the observation with header `h`, for a policy
    /// without log-probabilities or values (they are left 0).
    pub fn answering(h: &ObsHeader, depot: u32) -> ActionRecord {
        ActionRecord {
            episode: h.episode,
            world: h.world,
            vehicle: h.vehicle,
            decision: h.decision,
            depot,
            policy_version: h.policy_version,
            ..ActionRecord::default()
        }
    }

    /// The answer `depot` to the observation with header `h`, chosen by
    /// policy version `version` with `log_prob` and critic `value`.
    pub fn chosen(
        h: &ObsHeader,
        depot: u32,
        log_prob: f32,
        value: f32,
        version: u32,
    ) -> ActionRecord {
        ActionRecord {
            depot,
            log_prob,
            value,
            policy_version: version,
            ..ActionRecord::answering(h, depot)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_hash_is_stable_for_this_description() {
        assert_eq!(LAYOUT_HASH, fnv1a(layout::LAYOUT_DESCRIPTION.as_bytes()));
        assert_ne!(LAYOUT_HASH, fnv1a(b"another layout"));
    }

    #[test]
    fn action_record_is_40_bytes() {
        assert_eq!(std::mem::size_of::<ActionRecord>(), 40);
        assert_eq!(std::mem::align_of::<ActionRecord>(), 8);
    }
}
