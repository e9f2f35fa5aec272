//! Where each section of an observation block lies, given its capacities.

use crate::observation::{DEPOT_FEATURES, Edge, ObsHeader, PAYLOAD_FEATURES, VEHICLE_FEATURES};

/// The wire layout in words; its hash is [`crate::LAYOUT_HASH`]. Any change
/// to the header or the sections below must change this text.
pub(crate) const LAYOUT_DESCRIPTION: &str = "skyfleet-obs\n\
header: schema_version u32, header_bytes u32, layout_hash u64, episode u64, world u32, \
vehicle u32, decision u32, time u32, cap_vehicles u16, cap_depots u16, cap_payloads u16, \
flags u16, n_vehicles u16, n_depots u16, n_payloads u16, n_visible_depots u16, \
n_communicates u32, n_visits u32, n_has u32, n_assigned_to u32, n_depends u32, \
prev_reward f32, total_bytes u32, policy_version u32\n\
sections (8-aligned, in order): vehicle_features f32[cap_v][5], vehicle_ids u32[cap_v], \
depot_features f32[cap_d][4], depot_in_view u8[cap_d], action_mask u8[cap_d], \
payload_features f32[cap_p][4], payload_ids u32[cap_p], \
communicates (u16,u16)[cap_v*cap_v], visits (u16,u16)[cap_v*cap_d], has (u16,u16)[cap_p], \
assigned_to (u16,u16)[cap_p*cap_v], depends (u16,u16)[cap_p]\n\
features: vehicle [x_prev, y_prev, x_next, y_next, cap], depot [x, y, lambda, alpha], \
payload [payoff, x_dest, y_dest, size]\n";

/// The most nodes of each type an observation block can hold.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ObsCapacity {
    /// V_v: at most k_v vehicles (the ego vehicle included).
    pub vehicles: u16,
    /// D: every depot of the world.
    pub depots: u16,
    /// P_v: at most k_d * p_max queued requests.
    pub payloads: u16,
}

/// A byte range of one section.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Section {
    pub offset: usize,
    pub len: usize,
}

impl Section {
    pub fn range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.len
    }
}

/// Offsets of every section for one capacity.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ObsLayout {
    pub capacity: ObsCapacity,
    pub vehicle_features: Section,
    pub vehicle_ids: Section,
    pub depot_features: Section,
    pub depot_in_view: Section,
    pub action_mask: Section,
    pub payload_features: Section,
    pub payload_ids: Section,
    pub communicates: Section,
    pub visits: Section,
    pub has: Section,
    pub assigned_to: Section,
    pub depends: Section,
    /// Bytes of the whole block, a multiple of 8.
    pub total_bytes: usize,
}

const fn align8(n: usize) -> usize {
    (n + 7) & !7
}

impl ObsLayout {
    pub fn new(capacity: ObsCapacity) -> Self {
        let v = capacity.vehicles as usize;
        let d = capacity.depots as usize;
        let p = capacity.payloads as usize;
        let mut at = align8(std::mem::size_of::<ObsHeader>());
        let mut next = |len: usize| {
            let s = Section { offset: at, len };
            at = align8(at + len);
            s
        };
        let f32s = std::mem::size_of::<f32>();
        let edge = std::mem::size_of::<Edge>();
        let vehicle_features = next(v * VEHICLE_FEATURES * f32s);
        let vehicle_ids = next(v * 4);
        let depot_features = next(d * DEPOT_FEATURES * f32s);
        let depot_in_view = next(d);
        let action_mask = next(d);
        let payload_features = next(p * PAYLOAD_FEATURES * f32s);
        let payload_ids = next(p * 4);
        let communicates = next(v * v * edge);
        let visits = next(v * d * edge);
        let has = next(p * edge);
        let assigned_to = next(p * v * edge);
        let depends = next(p * edge);
        ObsLayout {
            capacity,
            vehicle_features,
            vehicle_ids,
            depot_features,
            depot_in_view,
            action_mask,
            payload_features,
            payload_ids,
            communicates,
            visits,
            has,
            assigned_to,
            depends,
            total_bytes: at,
        }
    }

    /// Every section with its name, in protocol order.
    pub fn sections(&self) -> [(&'static str, Section); 12] {
        [
            ("vehicle_features", self.vehicle_features),
            ("vehicle_ids", self.vehicle_ids),
            ("depot_features", self.depot_features),
            ("depot_in_view", self.depot_in_view),
            ("action_mask", self.action_mask),
            ("payload_features", self.payload_features),
            ("payload_ids", self.payload_ids),
            ("communicates", self.communicates),
            ("visits", self.visits),
            ("has", self.has),
            ("assigned_to", self.assigned_to),
            ("depends", self.depends),
        ]
    }

    /// Number of `u64` words of an aligned buffer holding one block.
    pub fn words(&self) -> usize {
        self.total_bytes / 8
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sections_are_aligned_disjoint_and_ordered() {
        let layout = ObsLayout::new(ObsCapacity {
            vehicles: 5,
            depots: 10,
            payloads: 25,
        });
        let mut end = std::mem::size_of::<ObsHeader>();
        for (_, s) in layout.sections() {
            assert_eq!(s.offset % 8, 0);
            assert!(s.offset >= end);
            end = s.offset + s.len;
        }
        assert!(layout.total_bytes >= end && layout.total_bytes.is_multiple_of(8));
        assert_eq!(layout.communicates.len, 25 * 4);
        assert_eq!(layout.assigned_to.len, 125 * 4);
    }
}
