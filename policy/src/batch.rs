//! Many HIGs of different sizes as one padded batch: node features per type,
//! presence masks, and per relation its edges in the form the layer reads
//! fastest, so a forward pass is a few batched tensor operations with no
//! loop over graphs. Built straight from observation blocks (in shared
//! memory or not).

use crate::nets::Architecture;
use burn::tensor::{Device, Tensor, TensorData};
use shm_schemas::{Edge, ObsReader};
use std::sync::Arc;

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

/// Relations the `-dself` networks add to [`RELATIONS`]: a node's own
/// features reach its embedding (vehicle and depot self loops), and every
/// depot hears the ego vehicle (the one that decides) on its own.
pub const EXTRA_RELATIONS: [(usize, usize); 3] = [
    (VEHICLE, VEHICLE), // self
    (DEPOT, DEPOT),     // self
    (VEHICLE, DEPOT),   // ego visits
];
pub const EXTRA_SELF_LOOPS: [bool; 3] = [true, true, false];

/// Feature widths per node type (vehicle, depot, payload), as on the wire.
pub const FEATURES: [usize; 3] = [5, 4, 4];

/// Widths of the ego-relative inputs the `-ego` networks add to each node
/// type's features ([`GraphBatch::ego_features`]).
pub const EGO_WIDTHS: [usize; 3] = [5, 4, 5];

/// A request's place in its depot's queue is divided by this: SPEC's p_max.
/// A config with longer queues gives places past 1, beyond what the shipped
/// models trained on.
const QUEUE_SCALE: f32 = 5.0;

/// Logit added where a dense relation has no edge: far below any real logit,
/// so those entries weigh exactly 0 after the softmax.
pub const NO_EDGE: f32 = -1e9;

/// The edges of one relation over the padded batch.
// Tensors are handles: the variants differ by a few words, not by data.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug)]
pub enum Edges {
    /// Every (destination, source) pair of each graph: `bias` [B, 1, N_dst,
    /// N_src] is 0 on an edge and [`NO_EDGE`] elsewhere; `has_in` [B, N_dst,
    /// 1] is 1 where a destination has at least one incoming edge.
    Dense { bias: Tensor<4>, has_in: Tensor<3> },
    /// Only i -> i for present nodes (`present` [B, N, 1]): a softmax over
    /// one edge is 1, so there is no attention to compute.
    SelfLoop { present: Tensor<3> },
    /// In host memory, for the CPU backend's fused layer (`fused/`).
    Host(Arc<HostEdges>),
}

/// A relation's edges over the flattened padded nodes (graph b's node i is
/// row b * N + i), in host memory.
#[derive(Debug)]
pub enum HostEdges {
    /// Incoming edges by destination row: row i's sources are
    /// `src[offsets[i]..offsets[i + 1]]`.
    Lists { offsets: Vec<u32>, src: Vec<u32> },
    /// Only i -> i where `present[i]` is 1.
    SelfLoop { present: Vec<f32> },
}

impl HostEdges {
    fn lists(bsz: usize, n_dst: usize, n_src: usize, graphs: &[&[Edge]]) -> HostEdges {
        let mut count = vec![0u32; bsz * n_dst + 1];
        for (b, edges) in graphs.iter().enumerate() {
            for e in *edges {
                count[b * n_dst + e.dst as usize + 1] += 1;
            }
        }
        for i in 1..count.len() {
            count[i] += count[i - 1];
        }
        let offsets = count.clone();
        let mut src = vec![0u32; *offsets.last().unwrap() as usize];
        for (b, edges) in graphs.iter().enumerate() {
            for e in *edges {
                let slot = &mut count[b * n_dst + e.dst as usize];
                src[*slot as usize] = (b * n_src + e.src as usize) as u32;
                *slot += 1;
            }
        }
        HostEdges::Lists { offsets, src }
    }
}

pub struct GraphBatch {
    pub size: usize,
    /// Padded node counts: vehicles, depots, payloads (at least 1 each).
    pub nodes: [usize; 3],
    /// Node features per type: [B, N_t, F_t].
    pub features: [Tensor<3>; 3],
    /// Presence per type: [B, N_t], 1 for a real node.
    pub present: [Tensor<2>; 3],
    /// Per relation of [`RELATIONS`].
    pub edges: [Edges; 5],
    /// The `-dself` networks' added encoder relations ([`EXTRA_RELATIONS`]):
    /// each vehicle to itself, each depot to itself, the ego vehicle to
    /// every depot. The depot self loop serves their decoder too.
    pub extra_edges: [Edges; 3],
    /// What each node is to the ego vehicle (vehicle 0, the one deciding),
    /// from the features above, in the same normalised units; the `-ego`
    /// networks read them beside the features. Vehicle: both ends of its
    /// leg less the ego's position, and its distance. Depot: its offset and
    /// distance from the ego, and 1 if in D_v. Payload: the distance from
    /// the ego to its depot, from its depot to its client, 1 if the ego can
    /// carry it, 1 if it is the one the ego would be assigned there (the
    /// first in the FIFO queue it can carry), and its place in the queue.
    /// `None` in a batch built [`GraphBatch::for_network`] for a network
    /// that does not read them.
    pub ego_features: Option<[Tensor<3>; 3]>,
    /// Per relation of the Enc-Dec decoder graph ([`crate::nets`]): g -> val,
    /// depots -> g, depots -> val, depots -> depots (among present depots).
    pub decoder_edges: [Edges; 4],
    /// [B, N_d]: 1 where the rebalancing mask lets the depot be chosen.
    pub action_mask: Tensor<2>,
    /// [B, N_d]: 1 at the deciding vehicle's own depot where the mask fell
    /// back (nothing it can carry at any depot, every depot in view) and it
    /// is at a depot, so staying is SPEC's free wait; a row of zeros
    /// elsewhere. What the `-masked-ego-stay` variant plays there. `None`
    /// in a batch built [`GraphBatch::for_network`] for a network that
    /// does not stay.
    pub wait_mask: Option<Tensor<2>>,
    /// [B, N_d]: 1 at the deciding vehicle's own depot where nothing in
    /// view is for it (no request of P_v it can carry) and it is at a
    /// depot; a row of zeros elsewhere. What `-ego-stay` plays there.
    /// `None` as `wait_mask` is.
    pub idle_mask: Option<Tensor<2>>,
}

/// Which of the inputs only some networks read a batch is built with.
#[derive(Clone, Copy)]
struct Extras {
    ego: bool,
    waits: bool,
}

impl Extras {
    const ALL: Extras = Extras {
        ego: true,
        waits: true,
    };
}

/// Whether `device` is burn's CPU backend. There each layer runs fused over
/// host edge lists (`fused/`); a GPU gets the dense form, a few
/// batched matrix products and masked softmaxes per relation.
pub fn on_cpu(device: &Device) -> bool {
    matches!(
        device.clone().without_autodiff().as_dispatch(),
        burn_dispatch::DispatchDevice::Flex(_)
    )
}

/// How a batch carries its edges.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EdgeForm {
    /// Host edge lists, for the CPU backend's fused layer.
    Host,
    /// Dense bias tensors, for a GPU.
    Dense,
}

/// 0 on each edge, [`NO_EDGE`] elsewhere, and which destinations have an edge.
fn dense(bsz: usize, n_dst: usize, n_src: usize, graphs: &[&[Edge]]) -> (Vec<f32>, Vec<f32>) {
    let mut bias = vec![NO_EDGE; bsz * n_dst * n_src];
    let mut has_in = vec![0.0; bsz * n_dst];
    for (b, edges) in graphs.iter().enumerate() {
        for e in *edges {
            bias[(b * n_dst + e.dst as usize) * n_src + e.src as usize] = 0.0;
            has_in[b * n_dst + e.dst as usize] = 1.0;
        }
    }
    (bias, has_in)
}

/// The edge form `device` runs fastest: host lists on the CPU, dense
/// tensors elsewhere.
fn fastest_form(device: &Device) -> EdgeForm {
    if on_cpu(device) {
        EdgeForm::Host
    } else {
        EdgeForm::Dense
    }
}

impl GraphBatch {
    /// Pads to the largest graph of the batch; edges in the form the device
    /// runs fastest. Every input any network reads is built.
    pub fn from_observations(obs: &[ObsReader<'_>], device: &Device) -> GraphBatch {
        GraphBatch::build(obs, device, fastest_form(device), Extras::ALL)
    }

    /// As [`GraphBatch::from_observations`], with only the inputs `arch`
    /// reads: the ego-relative rows cost a small network about a tenth of
    /// its decisions/s, so the networks that ignore them skip them, and
    /// the wait masks are built for the `-stay` variants alone.
    pub fn for_network(arch: Architecture, obs: &[ObsReader<'_>], device: &Device) -> GraphBatch {
        let extras = Extras {
            ego: arch.ego_inputs(),
            waits: arch.stays(),
        };
        GraphBatch::build(obs, device, fastest_form(device), extras)
    }

    /// As [`GraphBatch::from_observations`], with the edges in `form` (dense
    /// on the CPU runs the layers composed of burn operations, as on a GPU).
    pub fn with_edge_form(obs: &[ObsReader<'_>], device: &Device, form: EdgeForm) -> GraphBatch {
        GraphBatch::build(obs, device, form, Extras::ALL)
    }

    fn build(obs: &[ObsReader<'_>], device: &Device, form: EdgeForm, extras: Extras) -> GraphBatch {
        let with_ego = extras.ego;
        let bsz = obs.len().max(1);
        let max = |f: &dyn Fn(&ObsReader<'_>) -> usize| obs.iter().map(f).max().unwrap_or(0).max(1);
        let nv = max(&|o| o.header().n_vehicles as usize);
        let nd = max(&|o| o.header().n_depots as usize);
        let np = max(&|o| o.header().n_payloads as usize);
        let n = [nv, nd, np];
        let mut feats: [Vec<f32>; 3] = [0, 1, 2].map(|t| vec![0.0; bsz * n[t] * FEATURES[t]]);
        let mut present: [Vec<f32>; 3] = [0, 1, 2].map(|t| vec![0.0; bsz * n[t]]);
        let mut mask = vec![0.0; bsz * nd];
        let waits_len = if extras.waits { bsz * nd } else { 0 };
        let (mut wait, mut idle) = (vec![0.0; waits_len], vec![0.0; waits_len]);
        let ego_width = |t: usize| if with_ego { EGO_WIDTHS[t] } else { 0 };
        let mut ego_feats: [Vec<f32>; 3] = [0, 1, 2].map(|t| vec![0.0; bsz * n[t] * ego_width(t)]);
        for (b, o) in obs.iter().enumerate() {
            if with_ego {
                ego_inputs(o, b, n, &mut ego_feats);
            }
            for (i, f) in o.vehicle_features().iter().enumerate() {
                let w = FEATURES[VEHICLE];
                feats[VEHICLE][(b * nv + i) * w..][..w].copy_from_slice(f);
                present[VEHICLE][b * nv + i] = 1.0;
            }
            for (i, f) in o.depot_features().iter().enumerate() {
                let w = FEATURES[DEPOT];
                feats[DEPOT][(b * nd + i) * w..][..w].copy_from_slice(f);
                present[DEPOT][b * nd + i] = 1.0;
                mask[b * nd + i] = o.action_mask()[i] as f32;
            }
            if let Some(own) = extras
                .waits
                .then(|| own_depot_with_nothing_in_view(o))
                .flatten()
            {
                idle[b * nd + own] = 1.0;
                if o.header().flags & shm_schemas::FLAG_MASK_FALLBACK != 0 {
                    wait[b * nd + own] = 1.0;
                }
            }
            for (i, f) in o.payload_features().iter().enumerate() {
                let w = FEATURES[PAYLOAD];
                feats[PAYLOAD][(b * np + i) * w..][..w].copy_from_slice(f);
                present[PAYLOAD][b * np + i] = 1.0;
            }
        }
        let build = |n_dst: usize, n_src: usize, graphs: &[&[Edge]]| -> Edges {
            match form {
                EdgeForm::Host => {
                    Edges::Host(Arc::new(HostEdges::lists(bsz, n_dst, n_src, graphs)))
                }
                EdgeForm::Dense => {
                    let (bias, has_in) = dense(bsz, n_dst, n_src, graphs);
                    Edges::Dense {
                        bias: Tensor::from_data(
                            TensorData::new(bias, [bsz, 1, n_dst, n_src]),
                            device,
                        ),
                        has_in: Tensor::from_data(TensorData::new(has_in, [bsz, n_dst, 1]), device),
                    }
                }
            }
        };
        let self_loop = |present: Vec<f32>, n: usize| -> Edges {
            match form {
                EdgeForm::Host => Edges::Host(Arc::new(HostEdges::SelfLoop { present })),
                EdgeForm::Dense => Edges::SelfLoop {
                    present: Tensor::from_data(TensorData::new(present, [bsz, n, 1]), device),
                },
            }
        };
        let relation_edges = |r: usize| -> Edges {
            if r == 4 {
                // depends: each present payload's edge to itself.
                return self_loop(present[PAYLOAD].clone(), np);
            }
            let (s, d) = RELATIONS[r];
            let graphs: Vec<&[Edge]> = obs
                .iter()
                .map(|o| match r {
                    0 => o.communicates(),
                    1 => o.visits(),
                    2 => o.has(),
                    _ => o.assigned_to(),
                })
                .collect();
            build(n[d], n[s], &graphs)
        };
        let edges = [0, 1, 2, 3, 4].map(relation_edges);
        let ego: Vec<Vec<Edge>> = obs
            .iter()
            .map(|o| {
                (0..o.header().n_depots)
                    .map(|d| Edge { src: 0, dst: d })
                    .collect()
            })
            .collect();
        let extra_edges = [
            self_loop(present[VEHICLE].clone(), nv),
            self_loop(present[DEPOT].clone(), nd),
            build(
                nd,
                nv,
                &ego.iter().map(|g| g.as_slice()).collect::<Vec<_>>(),
            ),
        ];
        // The decoder graph: every present depot into g, into val, and into
        // every present depot; g into val.
        let depots: Vec<usize> = obs.iter().map(|o| o.header().n_depots as usize).collect();
        let into_one: Vec<Vec<Edge>> = depots
            .iter()
            .map(|&k| (0..k as u16).map(|i| Edge { src: i, dst: 0 }).collect())
            .collect();
        let among: Vec<Vec<Edge>> = depots
            .iter()
            .map(|&k| {
                let k = k as u16;
                (0..k)
                    .flat_map(|i| (0..k).map(move |j| Edge { src: j, dst: i }))
                    .collect()
            })
            .collect();
        fn slices(v: &[Vec<Edge>], bsz: usize) -> Vec<&[Edge]> {
            let mut out: Vec<&[Edge]> = v.iter().map(|g| g.as_slice()).collect();
            out.resize(bsz, &[]);
            out
        }
        // depots -> g and depots -> val are the same edges: built once.
        let to_one = build(1, nd, &slices(&into_one, bsz));
        let decoder_edges = [
            self_loop(vec![1.0; bsz], 1),
            to_one.clone(),
            to_one,
            build(nd, nd, &slices(&among, bsz)),
        ];
        let t3 = |v: Vec<f32>, a: usize, c: usize| {
            Tensor::<3>::from_data(TensorData::new(v, [bsz, a, c]), device)
        };
        let t2 =
            |v: Vec<f32>, a: usize| Tensor::<2>::from_data(TensorData::new(v, [bsz, a]), device);
        let [fv, fd, fp] = feats;
        let [pv, pd, pp] = present;
        let [ev, ed, ep] = ego_feats;
        GraphBatch {
            size: bsz,
            nodes: n,
            features: [
                t3(fv, nv, FEATURES[VEHICLE]),
                t3(fd, nd, FEATURES[DEPOT]),
                t3(fp, np, FEATURES[PAYLOAD]),
            ],
            present: [t2(pv, nv), t2(pd, nd), t2(pp, np)],
            ego_features: with_ego.then(|| {
                [
                    t3(ev, nv, EGO_WIDTHS[VEHICLE]),
                    t3(ed, nd, EGO_WIDTHS[DEPOT]),
                    t3(ep, np, EGO_WIDTHS[PAYLOAD]),
                ]
            }),
            edges,
            extra_edges,
            decoder_edges,
            action_mask: t2(mask, nd),
            wait_mask: extras.waits.then(|| t2(wait, nd)),
            idle_mask: extras.waits.then(|| t2(idle, nd)),
        }
    }
}

/// The depot the deciding vehicle stands at, where no request in view is
/// one it can carry (P_v holds every request queued at D_v). A fallen-back
/// mask implies it: nothing it can carry at any depot.
fn own_depot_with_nothing_in_view(o: &ObsReader<'_>) -> Option<usize> {
    // Idle: both ends of its leg are where it is; a depot's position is
    // normalised by the same division, so equal places are equal floats.
    let ego = o.vehicle_features().first()?;
    if o.payload_features().iter().any(|p| p[3] <= ego[4]) {
        return None;
    }
    o.depot_features()
        .iter()
        .position(|d| d[0] == ego[2] && d[1] == ego[3])
}

/// Graph `b`'s rows of [`GraphBatch::ego_features`], padded to `n` nodes.
fn ego_inputs(o: &ObsReader<'_>, b: usize, n: [usize; 3], out: &mut [Vec<f32>; 3]) {
    let vehicles = o.vehicle_features();
    let depots = o.depot_features();
    let payloads = o.payload_features();
    let Some(ego) = vehicles.first() else {
        return;
    };
    // The deciding vehicle is idle: both ends of its leg are where it is.
    let (ex, ey) = (ego[2], ego[3]);
    let dist = |x: f32, y: f32| ((x - ex).powi(2) + (y - ey).powi(2)).sqrt();
    for (i, f) in vehicles.iter().enumerate() {
        let row = &mut out[VEHICLE][(b * n[VEHICLE] + i) * EGO_WIDTHS[VEHICLE]..];
        row[..5].copy_from_slice(&[f[0] - ex, f[1] - ey, f[2] - ex, f[3] - ey, dist(f[2], f[3])]);
    }
    // P_v is written FIFO within each depot (docs/protocol.md), so the
    // request the ego would be assigned at a depot is its first there that
    // the ego can carry.
    let mut queued = vec![0u16; depots.len()];
    let mut claimed = vec![false; depots.len()];
    for e in o.has() {
        let (p, di) = (payloads[e.src as usize], e.dst as usize);
        let d = depots[di];
        let trip = ((p[1] - d[0]).powi(2) + (p[2] - d[1]).powi(2)).sqrt();
        let carriable = p[3] <= ego[4];
        let assigned = carriable && !claimed[di];
        claimed[di] |= carriable;
        let place = queued[di] as f32 / QUEUE_SCALE;
        queued[di] += 1;
        let row = &mut out[PAYLOAD][(b * n[PAYLOAD] + e.src as usize) * EGO_WIDTHS[PAYLOAD]..];
        row[..5].copy_from_slice(&[
            dist(d[0], d[1]),
            trip,
            carriable as u8 as f32,
            assigned as u8 as f32,
            place,
        ]);
    }
    for (i, f) in depots.iter().enumerate() {
        let row = &mut out[DEPOT][(b * n[DEPOT] + i) * EGO_WIDTHS[DEPOT]..];
        let in_view = o.depot_in_view()[i] as f32;
        row[..4].copy_from_slice(&[f[0] - ex, f[1] - ey, dist(f[0], f[1]), in_view]);
    }
}
