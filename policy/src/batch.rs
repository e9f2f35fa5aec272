//! Many HIGs of different sizes as one padded batch of dense tensors: node
//! features per type, one 0/1 adjacency per relation (destination x
//! source), and presence masks, so a forward pass is a few batched matrix
//! products with no loop over graphs. Built straight from observation
//! blocks (in shared memory or not).

use burn::tensor::{Device, Tensor, TensorData};
use shm_schemas::{Edge, ObsReader};

/// Node types of the encoder graph, in this order.
pub const VEHICLE: usize = 0;
pub const DEPOT: usize = 1;
pub const PAYLOAD: usize = 2;

/// The five relations of Algorithm 1: (source type, destination type).
pub const RELATIONS: [(usize, usize); 5] = [
    (VEHICLE, VEHICLE), // communicates
    (VEHICLE, DEPOT),   // visits
    (PAYLOAD, DEPOT),   // has
    (PAYLOAD, VEHICLE), // assigned_to
    (PAYLOAD, PAYLOAD), // depends
];

/// Relations whose edges are only self loops (depends).
pub const SELF_LOOPS: [bool; 5] = [false, false, false, false, true];

pub struct GraphBatch {
    pub size: usize,
    /// Padded node counts: vehicles, depots, payloads (at least 1 each).
    pub nodes: [usize; 3],
    /// Node features per type: [B, N_t, F_t].
    pub features: [Tensor<3>; 3],
    /// Presence per type: [B, N_t], 1 for a real node.
    pub present: [Tensor<2>; 3],
    /// Per relation of [`RELATIONS`]: [B, N_dst, N_src], 1 where an edge is.
    pub adjacency: [Tensor<3>; 5],
    /// [B, N_d]: 1 where the rebalancing mask lets the depot be chosen.
    pub action_mask: Tensor<2>,
}

fn fill_edges(buf: &mut [f32], b: usize, n_dst: usize, n_src: usize, edges: &[Edge]) {
    let base = b * n_dst * n_src;
    for e in edges {
        buf[base + e.dst as usize * n_src + e.src as usize] = 1.0;
    }
}

impl GraphBatch {
    /// Pads to the largest graph of the batch.
    pub fn from_observations(obs: &[ObsReader<'_>], device: &Device) -> GraphBatch {
        let bsz = obs.len().max(1);
        let max = |f: &dyn Fn(&ObsReader<'_>) -> usize| obs.iter().map(f).max().unwrap_or(0).max(1);
        let nv = max(&|o| o.header().n_vehicles as usize);
        let nd = max(&|o| o.header().n_depots as usize);
        let np = max(&|o| o.header().n_payloads as usize);
        let n = [nv, nd, np];
        let widths = [5, 4, 4];
        let mut feats: [Vec<f32>; 3] = [0, 1, 2].map(|t| vec![0.0; bsz * n[t] * widths[t]]);
        let mut present: [Vec<f32>; 3] = [0, 1, 2].map(|t| vec![0.0; bsz * n[t]]);
        let mut adj: [Vec<f32>; 5] = RELATIONS.map(|(s, d)| vec![0.0; bsz * n[d] * n[s]]);
        let mut mask = vec![0.0; bsz * nd];
        for (b, o) in obs.iter().enumerate() {
            for (i, f) in o.vehicle_features().iter().enumerate() {
                feats[VEHICLE][(b * nv + i) * 5..][..5].copy_from_slice(f);
                present[VEHICLE][b * nv + i] = 1.0;
            }
            for (i, f) in o.depot_features().iter().enumerate() {
                feats[DEPOT][(b * nd + i) * 4..][..4].copy_from_slice(f);
                present[DEPOT][b * nd + i] = 1.0;
                mask[b * nd + i] = o.action_mask()[i] as f32;
            }
            for (i, f) in o.payload_features().iter().enumerate() {
                feats[PAYLOAD][(b * np + i) * 4..][..4].copy_from_slice(f);
                present[PAYLOAD][b * np + i] = 1.0;
            }
            let edges = [
                o.communicates(),
                o.visits(),
                o.has(),
                o.assigned_to(),
                o.depends(),
            ];
            for (r, (s, d)) in RELATIONS.iter().enumerate() {
                fill_edges(&mut adj[r], b, n[*d], n[*s], edges[r]);
            }
        }
        let t3 = |v: Vec<f32>, a: usize, c: usize| {
            Tensor::<3>::from_data(TensorData::new(v, [bsz, a, c]), device)
        };
        let t2 =
            |v: Vec<f32>, a: usize| Tensor::<2>::from_data(TensorData::new(v, [bsz, a]), device);
        let [fv, fd, fp] = feats;
        let [pv, pd, pp] = present;
        let [a0, a1, a2, a3, a4] = adj;
        GraphBatch {
            size: bsz,
            nodes: n,
            features: [t3(fv, nv, 5), t3(fd, nd, 4), t3(fp, np, 4)],
            present: [t2(pv, nv), t2(pd, nd), t2(pp, np)],
            adjacency: [
                t3(a0, nv, nv),
                t3(a1, nd, nv),
                t3(a2, nd, np),
                t3(a3, nv, np),
                t3(a4, np, np),
            ],
            action_mask: t2(mask, nd),
        }
    }
}
