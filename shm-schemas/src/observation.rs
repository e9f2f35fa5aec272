//! The HIG observation block: header, typed views for writing and reading.

use crate::layout::{ObsCapacity, ObsLayout, Section};
use crate::{LAYOUT_HASH, SCHEMA_VERSION};
use bytemuck::{Pod, Zeroable};

/// Vehicle node features: x_prev, y_prev, x_next, y_next, capacity.
pub const VEHICLE_FEATURES: usize = 5;
/// Depot node features: x, y, arrival rate, expected payload size.
pub const DEPOT_FEATURES: usize = 4;
/// Payload node features: payoff, destination x, destination y, size.
pub const PAYLOAD_FEATURES: usize = 4;

/// A directed edge between two nodes, as indices into their node lists
/// (vehicle index into V_v, depot id into D, payload index into P_v).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable)]
pub struct Edge {
    pub src: u16,
    pub dst: u16,
}

wire_record! {
/// Fixed header at byte 0 of every observation block (88 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct ObsHeader {
    pub schema_version: u32,
    pub header_bytes: u32,
    pub layout_hash: u64,
    /// Episode index within the run (its seed derives from it).
    pub episode: u64,
    /// World slot that plays the episode.
    pub world: u32,
    /// Global id of the ego vehicle (vehicle node 0).
    pub vehicle: u32,
    /// The ego vehicle's decision index in this episode (0-based).
    pub decision: u32,
    /// The active timestep (dt) of this decision.
    pub time: u32,
    pub cap_vehicles: u16,
    pub cap_depots: u16,
    pub cap_payloads: u16,
    /// Bit 0: every in-view depot would have been masked, so none is.
    pub flags: u16,
    pub n_vehicles: u16,
    pub n_depots: u16,
    pub n_payloads: u16,
    pub n_visible_depots: u16,
    pub n_communicates: u32,
    pub n_visits: u32,
    pub n_has: u32,
    pub n_assigned_to: u32,
    pub n_depends: u32,
    /// Reward earned by the ego vehicle's previous decision (0 at its first).
    pub prev_reward: f32,
    pub total_bytes: u32,
    /// The weights version that must answer this observation (0 outside training).
    pub policy_version: u32,
}
}

/// Flag bit: the rebalancing mask fell back to "nothing masked".
pub const FLAG_MASK_FALLBACK: u16 = 1;
/// Flag bit: a training window's boundary observation, sent to the learner
/// only (never answered); `prev_reward` then holds what the ego's last
/// decision earns, realised or still in flight.
pub const FLAG_BOUNDARY: u16 = 2;

/// Why a byte block is not a readable observation.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SchemaError {
    TooShort {
        needed: usize,
        got: usize,
    },
    Misaligned,
    Version {
        expected: u32,
        got: u32,
    },
    LayoutHash {
        expected: u64,
        got: u64,
    },
    CountOverCapacity {
        field: &'static str,
        count: usize,
        capacity: usize,
    },
    EdgeOutOfRange {
        relation: &'static str,
        index: usize,
    },
}

impl std::fmt::Display for SchemaError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SchemaError::TooShort { needed, got } => {
                write!(
                    f,
                    "observation block too short: needs {needed} bytes, got {got}"
                )
            }
            SchemaError::Misaligned => write!(f, "observation block is not 8-byte aligned"),
            SchemaError::Version { expected, got } => {
                write!(
                    f,
                    "schema version mismatch: this program speaks {expected}, block has {got}"
                )
            }
            SchemaError::LayoutHash { expected, got } => write!(
                f,
                "layout hash mismatch: this program has {expected:#018x}, block has {got:#018x}"
            ),
            SchemaError::CountOverCapacity {
                field,
                count,
                capacity,
            } => {
                write!(
                    f,
                    "header field {field} = {count} exceeds its capacity {capacity}"
                )
            }
            SchemaError::EdgeOutOfRange { relation, index } => {
                write!(
                    f,
                    "edge {index} of relation {relation} names a node that is not present"
                )
            }
        }
    }
}

impl std::error::Error for SchemaError {}

fn cast<T: Pod>(buf: &[u8], s: Section) -> &[T] {
    bytemuck::cast_slice(&buf[s.range()])
}

/// Writes one observation in place into a block of `layout.total_bytes`.
/// Sections are filled by index; `finish` writes the header's counts.
pub struct ObsWriter<'a> {
    layout: &'a ObsLayout,
    buf: &'a mut [u8],
}

/// Mutable views of every section, for a builder that fills several at once.
pub struct ObsSectionsMut<'a> {
    pub vehicle_features: &'a mut [[f32; VEHICLE_FEATURES]],
    pub vehicle_ids: &'a mut [u32],
    pub depot_features: &'a mut [[f32; DEPOT_FEATURES]],
    pub depot_in_view: &'a mut [u8],
    pub action_mask: &'a mut [u8],
    pub payload_features: &'a mut [[f32; PAYLOAD_FEATURES]],
    pub payload_ids: &'a mut [u32],
    pub communicates: &'a mut [Edge],
    pub visits: &'a mut [Edge],
    pub has: &'a mut [Edge],
    pub assigned_to: &'a mut [Edge],
    pub depends: &'a mut [Edge],
}

impl<'a> ObsWriter<'a> {
    /// `buf` must be 8-byte aligned and at least `layout.total_bytes` long.
    pub fn new(layout: &'a ObsLayout, buf: &'a mut [u8]) -> Result<Self, SchemaError> {
        if buf.len() < layout.total_bytes {
            return Err(SchemaError::TooShort {
                needed: layout.total_bytes,
                got: buf.len(),
            });
        }
        if !(buf.as_ptr() as usize).is_multiple_of(8) {
            return Err(SchemaError::Misaligned);
        }
        Ok(ObsWriter {
            layout,
            buf: &mut buf[..layout.total_bytes],
        })
    }

    pub fn layout(&self) -> &ObsLayout {
        self.layout
    }

    /// Splits the block into its header and every section, all mutable.
    pub fn sections(&mut self) -> (&mut ObsHeader, ObsSectionsMut<'_>) {
        let l = self.layout;
        let (head, rest) = self.buf.split_at_mut(l.vehicle_features.offset);
        let header: &mut ObsHeader =
            bytemuck::from_bytes_mut(&mut head[..std::mem::size_of::<ObsHeader>()]);
        // Split the tail at each section boundary so the borrows are disjoint.
        let base = l.vehicle_features.offset;
        let order = [
            l.vehicle_features,
            l.vehicle_ids,
            l.depot_features,
            l.depot_in_view,
            l.action_mask,
            l.payload_features,
            l.payload_ids,
            l.communicates,
            l.visits,
            l.has,
            l.assigned_to,
            l.depends,
        ];
        let mut parts: [&mut [u8]; 12] = Default::default();
        let mut rest = rest;
        let mut at = base;
        for (i, s) in order.iter().enumerate() {
            let (_, tail) = std::mem::take(&mut rest).split_at_mut(s.offset - at);
            let (this, tail) = tail.split_at_mut(s.len);
            parts[i] = this;
            rest = tail;
            at = s.offset + s.len;
        }
        let [vf, vi, df, dv, am, pf, pi, co, vs, ha, at_, de] = parts;
        (
            header,
            ObsSectionsMut {
                vehicle_features: bytemuck::cast_slice_mut(vf),
                vehicle_ids: bytemuck::cast_slice_mut(vi),
                depot_features: bytemuck::cast_slice_mut(df),
                depot_in_view: dv,
                action_mask: am,
                payload_features: bytemuck::cast_slice_mut(pf),
                payload_ids: bytemuck::cast_slice_mut(pi),
                communicates: bytemuck::cast_slice_mut(co),
                visits: bytemuck::cast_slice_mut(vs),
                has: bytemuck::cast_slice_mut(ha),
                assigned_to: bytemuck::cast_slice_mut(at_),
                depends: bytemuck::cast_slice_mut(de),
            },
        )
    }

    /// Stamps the identity fields every block carries.
    pub fn stamp_header(header: &mut ObsHeader, layout: &ObsLayout) {
        header.schema_version = SCHEMA_VERSION;
        header.header_bytes = std::mem::size_of::<ObsHeader>() as u32;
        header.layout_hash = LAYOUT_HASH;
        header.cap_vehicles = layout.capacity.vehicles;
        header.cap_depots = layout.capacity.depots;
        header.cap_payloads = layout.capacity.payloads;
        header.total_bytes = layout.total_bytes as u32;
        header.policy_version = 0;
    }
}

/// A validated, read-only view of one observation block.
#[derive(Clone, Copy)]
pub struct ObsReader<'a> {
    layout: ObsLayout,
    buf: &'a [u8],
}

impl<'a> ObsReader<'a> {
    /// Checks version, layout hash, capacities and every count and edge.
    pub fn new(buf: &'a [u8]) -> Result<Self, SchemaError> {
        Self::checked(buf, true)
    }

    fn checked(buf: &'a [u8], edges: bool) -> Result<Self, SchemaError> {
        let hsize = std::mem::size_of::<ObsHeader>();
        if buf.len() < hsize {
            return Err(SchemaError::TooShort {
                needed: hsize,
                got: buf.len(),
            });
        }
        if !(buf.as_ptr() as usize).is_multiple_of(8) {
            return Err(SchemaError::Misaligned);
        }
        let h: &ObsHeader = bytemuck::from_bytes(&buf[..hsize]);
        if h.schema_version != SCHEMA_VERSION {
            return Err(SchemaError::Version {
                expected: SCHEMA_VERSION,
                got: h.schema_version,
            });
        }
        if h.layout_hash != LAYOUT_HASH {
            return Err(SchemaError::LayoutHash {
                expected: LAYOUT_HASH,
                got: h.layout_hash,
            });
        }
        let layout = ObsLayout::new(ObsCapacity {
            vehicles: h.cap_vehicles,
            depots: h.cap_depots,
            payloads: h.cap_payloads,
        });
        if buf.len() < layout.total_bytes {
            return Err(SchemaError::TooShort {
                needed: layout.total_bytes,
                got: buf.len(),
            });
        }
        let r = ObsReader { layout, buf };
        r.validate(edges)?;
        Ok(r)
    }

    /// Checks only the header (version, hash, capacities, counts), not each
    /// edge: for blocks this process has just written itself.
    pub fn new_trusted(buf: &'a [u8]) -> Result<Self, SchemaError> {
        Self::checked(buf, false)
    }

    fn validate(&self, edges: bool) -> Result<(), SchemaError> {
        let h = self.header();
        let (v, d, p) = (
            h.cap_vehicles as usize,
            h.cap_depots as usize,
            h.cap_payloads as usize,
        );
        let checks: [(&'static str, usize, usize); 9] = [
            ("n_vehicles", h.n_vehicles as usize, v),
            ("n_depots", h.n_depots as usize, d),
            ("n_payloads", h.n_payloads as usize, p),
            (
                "n_visible_depots",
                h.n_visible_depots as usize,
                h.n_depots as usize,
            ),
            ("n_communicates", h.n_communicates as usize, v * v),
            ("n_visits", h.n_visits as usize, v * d),
            ("n_has", h.n_has as usize, p),
            ("n_assigned_to", h.n_assigned_to as usize, p * v),
            ("n_depends", h.n_depends as usize, p),
        ];
        for (field, count, capacity) in checks {
            if count > capacity {
                return Err(SchemaError::CountOverCapacity {
                    field,
                    count,
                    capacity,
                });
            }
        }
        if !edges {
            return Ok(());
        }
        let (nv, nd, np) = (h.n_vehicles, h.n_depots, h.n_payloads);
        let relations: [(&'static str, &[Edge], u16, u16); 5] = [
            ("communicates", self.communicates(), nv, nv),
            ("visits", self.visits(), nv, nd),
            ("has", self.has(), np, nd),
            ("assigned_to", self.assigned_to(), np, nv),
            ("depends", self.depends(), np, np),
        ];
        for (relation, edges, src_n, dst_n) in relations {
            if let Some(index) = edges.iter().position(|e| e.src >= src_n || e.dst >= dst_n) {
                return Err(SchemaError::EdgeOutOfRange { relation, index });
            }
        }
        Ok(())
    }

    pub fn layout(&self) -> &ObsLayout {
        &self.layout
    }

    pub fn header(&self) -> &'a ObsHeader {
        bytemuck::from_bytes(&self.buf[..std::mem::size_of::<ObsHeader>()])
    }

    fn used<T: Pod>(&self, s: Section, n: usize) -> &'a [T] {
        &cast::<T>(self.buf, s)[..n]
    }

    pub fn vehicle_features(&self) -> &'a [[f32; VEHICLE_FEATURES]] {
        self.used(
            self.layout.vehicle_features,
            self.header().n_vehicles as usize,
        )
    }
    pub fn vehicle_ids(&self) -> &'a [u32] {
        self.used(self.layout.vehicle_ids, self.header().n_vehicles as usize)
    }
    pub fn depot_features(&self) -> &'a [[f32; DEPOT_FEATURES]] {
        self.used(self.layout.depot_features, self.header().n_depots as usize)
    }
    /// 1 where the depot is one of the ego vehicle's k_d nearest (D_v).
    pub fn depot_in_view(&self) -> &'a [u8] {
        self.used(self.layout.depot_in_view, self.header().n_depots as usize)
    }
    /// 1 where the depot may be chosen, 0 where the rebalancing mask hides it.
    pub fn action_mask(&self) -> &'a [u8] {
        self.used(self.layout.action_mask, self.header().n_depots as usize)
    }
    pub fn payload_features(&self) -> &'a [[f32; PAYLOAD_FEATURES]] {
        self.used(
            self.layout.payload_features,
            self.header().n_payloads as usize,
        )
    }
    pub fn payload_ids(&self) -> &'a [u32] {
        self.used(self.layout.payload_ids, self.header().n_payloads as usize)
    }
    pub fn communicates(&self) -> &'a [Edge] {
        self.used(
            self.layout.communicates,
            self.header().n_communicates as usize,
        )
    }
    pub fn visits(&self) -> &'a [Edge] {
        self.used(self.layout.visits, self.header().n_visits as usize)
    }
    pub fn has(&self) -> &'a [Edge] {
        self.used(self.layout.has, self.header().n_has as usize)
    }
    pub fn assigned_to(&self) -> &'a [Edge] {
        self.used(
            self.layout.assigned_to,
            self.header().n_assigned_to as usize,
        )
    }
    pub fn depends(&self) -> &'a [Edge] {
        self.used(self.layout.depends, self.header().n_depends as usize)
    }
}

/// An owned, 8-byte aligned block for one observation (in-process use).
pub struct ObsBuffer {
    layout: ObsLayout,
    words: Vec<u64>,
}

impl ObsBuffer {
    pub fn new(layout: ObsLayout) -> Self {
        ObsBuffer {
            layout,
            words: vec![0; layout.words()],
        }
    }
    pub fn layout(&self) -> &ObsLayout {
        &self.layout
    }
    pub fn bytes(&self) -> &[u8] {
        bytemuck::cast_slice(&self.words)
    }
    pub fn bytes_mut(&mut self) -> &mut [u8] {
        bytemuck::cast_slice_mut(&mut self.words)
    }
    pub fn writer(&mut self) -> ObsWriter<'_> {
        let layout = &self.layout;
        let buf: &mut [u8] = bytemuck::cast_slice_mut(&mut self.words);
        ObsWriter { layout, buf }
    }
    pub fn reader(&self) -> Result<ObsReader<'_>, SchemaError> {
        ObsReader::new(self.bytes())
    }
    /// A reader that skips the per-edge checks (see [`ObsReader::new_trusted`]).
    pub fn reader_trusted(&self) -> Result<ObsReader<'_>, SchemaError> {
        ObsReader::new_trusted(self.bytes())
    }
}

// The header's size is part of the wire contract.
const _: () = assert!(std::mem::size_of::<ObsHeader>() == 88);

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> ObsBuffer {
        ObsBuffer::new(ObsLayout::new(ObsCapacity {
            vehicles: 2,
            depots: 3,
            payloads: 2,
        }))
    }

    #[test]
    fn written_block_reads_back() {
        let mut b = small();
        let layout = *b.layout();
        {
            let mut w = b.writer();
            let (h, s) = w.sections();
            ObsWriter::stamp_header(h, &layout);
            h.n_vehicles = 2;
            h.n_depots = 3;
            h.n_payloads = 1;
            s.vehicle_ids[..2].copy_from_slice(&[7, 3]);
            s.has[0] = Edge { src: 0, dst: 2 };
            h.n_has = 1;
        }
        let r = b.reader().unwrap();
        assert_eq!(r.vehicle_ids(), &[7, 3]);
        assert_eq!(r.has(), &[Edge { src: 0, dst: 2 }]);
        assert_eq!(r.depot_features().len(), 3);
    }

    #[test]
    fn reader_refuses_wrong_version_hash_counts_and_edges() {
        let mut b = small();
        let layout = *b.layout();
        let mut w = b.writer();
        let (h, _) = w.sections();
        ObsWriter::stamp_header(h, &layout);
        let good = *h;
        type Spoil = (fn(&mut ObsHeader), &'static str);
        let cases: [Spoil; 4] = [
            (|h| h.schema_version += 1, "version"),
            (|h| h.layout_hash ^= 1, "hash"),
            (|h| h.n_payloads = 3, "capacity"),
            (
                |h| {
                    h.n_has = 1;
                    h.n_payloads = 0;
                },
                "not present",
            ),
        ];
        for (spoil, words) in cases {
            {
                let mut w = b.writer();
                let (h, _) = w.sections();
                *h = good;
                spoil(h);
            }
            let err = b
                .reader()
                .err()
                .expect("a spoiled header is refused")
                .to_string();
            assert!(err.contains(words), "{err} should mention {words}");
        }
        assert!(ObsReader::new(&b.bytes()[..50]).is_err());
    }

    /// Every accessor of a reader that accepted the block.
    fn read_everything(r: &ObsReader) -> usize {
        let h = r.header();
        let edges = [
            r.communicates(),
            r.visits(),
            r.has(),
            r.assigned_to(),
            r.depends(),
        ];
        let (nv, nd, np) = (h.n_vehicles, h.n_depots, h.n_payloads);
        let ends = [(nv, nv), (nv, nd), (np, nd), (np, nv), (np, np)];
        for (es, (src_n, dst_n)) in edges.iter().zip(ends) {
            assert!(es.iter().all(|e| e.src < src_n && e.dst < dst_n));
        }
        r.vehicle_features().len()
            + r.vehicle_ids().len()
            + r.depot_features().len()
            + r.depot_in_view().len()
            + r.action_mask().len()
            + r.payload_features().len()
            + r.payload_ids().len()
    }

    use proptest::prelude::*;

    proptest! {
        // What a daemon of another version, or any process, might write:
        // the reader refuses it or every accessor stays inside the block.
        #[test]
        fn any_bytes_are_refused_or_read_in_bounds(words in proptest::collection::vec(any::<u64>(), 0..600)) {
            let bytes: &[u8] = bytemuck::cast_slice(&words);
            if let Ok(r) = ObsReader::new(bytes) {
                read_everything(&r);
            }
        }

        #[test]
        fn a_block_with_any_header_is_refused_or_read_in_bounds(
            header in proptest::collection::vec(any::<u16>(), 44),
            keep_version in any::<bool>(),
            body in proptest::collection::vec(any::<u64>(), 0..64),
            truncate in 0usize..2048,
        ) {
            let mut b = small();
            let layout = *b.layout();
            {
                let mut w = b.writer();
                let (h, _) = w.sections();
                let raw: &mut [u16] = bytemuck::cast_slice_mut(std::slice::from_mut(h));
                raw.copy_from_slice(&header);
                if keep_version {
                    // Past the version and hash checks, so the counts are what is tried.
                    h.schema_version = SCHEMA_VERSION;
                    h.layout_hash = LAYOUT_HASH;
                    h.cap_vehicles = layout.capacity.vehicles;
                    h.cap_depots = layout.capacity.depots;
                    h.cap_payloads = layout.capacity.payloads;
                }
            }
            let hsize = std::mem::size_of::<ObsHeader>();
            let bytes = b.bytes_mut();
            let rest: &[u8] = bytemuck::cast_slice(&body);
            let n = rest.len().min(bytes.len() - hsize);
            bytes[hsize..hsize + n].copy_from_slice(&rest[..n]);
            let len = bytes.len().saturating_sub(truncate % 64 * 8);
            if let Ok(r) = ObsReader::new(&b.bytes()[..len]) {
                read_everything(&r);
            }
        }
    }
}
