//! One heterogeneous graph layer over a padded batch: composed of burn
//! operations over dense relations (any device), or on the CPU as fused
//! operations over host edge lists (`fused/`, the same function).
//!
//! HetGAT (SPEC "Policies"): for relation phi from type s to type t, the
//! source is projected by W_phi, the destination by its type's W; attention
//! logits LeakyReLU(a_phi . [W h_i || W_phi h_j]) are soft-maxed over the
//! incoming edges of that relation; the weighted sum goes through LeakyReLU;
//! a node's output is the mean over the relations that end at its type.
//! Heads are concatenated, each of width = layer width / heads. HetGCN is the
//! same layer with the attention replaced by the mean over incoming edges.

use crate::batch::{Edges, HostEdges};
use crate::fused;
use burn::module::{Module, Param};
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::tensor::activation::{relu, softmax};
use burn::tensor::{Device, Tensor};

pub const SLOPE: f64 = 0.2;

/// LeakyReLU with slope [`SLOPE`], as 0.2 x + 0.8 relu(x): relu has its own
/// kernel and backward in burn, while burn's generic leaky_relu is a
/// comparison, a scaling and a select, each recorded for the backward pass.
pub fn leaky<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    relu(x.clone()) * (1.0 - SLOPE) + x * SLOPE
}

#[derive(Module, Debug)]
pub struct Relation {
    /// W_phi: source features into the destination type's width.
    project: Linear,
    /// The attention vector a_phi, split into its destination and source halves: [heads, width/heads].
    att_dst: Option<Param<Tensor<2>>>,
    att_src: Option<Param<Tensor<2>>>,
    src: usize,
    dst: usize,
    /// Only self edges (depends, g -> val): a softmax over one edge is 1, so
    /// the message is the projection itself (the batch gives these edges as
    /// [`Edges::SelfLoop`]).
    self_loop: bool,
}

#[derive(Module, Debug)]
pub struct HetLayer {
    /// W per node type (the destination side of the attention logits).
    project_dst: Vec<Linear>,
    relations: Vec<Relation>,
    heads: usize,
    out_widths: Vec<usize>,
    attention: bool,
}

fn linear(d_in: usize, d_out: usize, device: &Device) -> Linear {
    LinearConfig::new(d_in, d_out).with_bias(false).init(device)
}

impl HetLayer {
    /// `relations` are (source type, destination type) pairs; `self_loops`
    /// marks those whose edges are only i -> i.
    pub fn new(
        in_widths: &[usize],
        out_widths: &[usize],
        heads: usize,
        relations: &[(usize, usize)],
        self_loops: &[bool],
        attention: bool,
        device: &Device,
    ) -> HetLayer {
        let att = |t: usize| {
            let c = out_widths[t] / heads;
            Initializer::XavierUniform { gain: 1.0 }.init_with([heads, c], Some(c), Some(1), device)
        };
        HetLayer {
            project_dst: if attention {
                in_widths
                    .iter()
                    .zip(out_widths)
                    .map(|(&i, &o)| linear(i, o, device))
                    .collect()
            } else {
                Vec::new()
            },
            relations: relations
                .iter()
                .zip(self_loops)
                .map(|(&(src, dst), &self_loop)| Relation {
                    project: linear(in_widths[src], out_widths[dst], device),
                    att_dst: attention.then(|| att(dst)),
                    att_src: attention.then(|| att(dst)),
                    src,
                    dst,
                    self_loop,
                })
                .collect(),
            heads,
            out_widths: out_widths.to_vec(),
            attention,
        }
    }

    /// `h[t]`: [B, N_t, F_t]; `edges[r]`: relation r's edges in the batch.
    pub fn forward(&self, h: &[Tensor<3>], edges: &[Edges]) -> Vec<Tensor<3>> {
        if edges.iter().all(|e| matches!(e, Edges::Host(_))) {
            return (0..h.len())
                .map(|t| self.fused_update(t, h, edges))
                .collect();
        }
        let mut sums: Vec<Option<Tensor<3>>> = vec![None; h.len()];
        let mut counts = vec![0usize; h.len()];
        for (r, rel) in self.relations.iter().enumerate() {
            let values = apply(rel.project.weight.val(), h[rel.src].clone()); // [B,Ns,W]
            let message = match &edges[r] {
                // Each present node's one edge to itself.
                Edges::SelfLoop { present } => values * present.clone(),
                Edges::Dense { bias, has_in } => self.dense(rel, h, values, bias, has_in),
                Edges::Host(_) => panic!("a batch mixes host edge lists with device edges"),
            };
            debug_assert!(!rel.self_loop || matches!(edges[r], Edges::SelfLoop { .. }));
            let message = leaky(message);
            sums[rel.dst] = Some(match sums[rel.dst].take() {
                Some(s) => s + message,
                None => message,
            });
            counts[rel.dst] += 1;
        }
        sums.into_iter()
            .zip(counts)
            .zip(h)
            .zip(&self.out_widths)
            .map(|(((s, c), x), &w)| match s {
                Some(s) => s / c as f32,
                None => {
                    let [b, n, _] = x.dims();
                    Tensor::zeros([b, n, w], &x.device())
                }
            })
            .collect()
    }

    /// Type `t`'s output as one fused CPU operation over host edge lists:
    /// the same function as the composed path above.
    fn fused_update(&self, t: usize, h: &[Tensor<3>], edges: &[Edges]) -> Tensor<3> {
        let [b, n, _] = h[t].dims();
        let width = self.out_widths[t];
        let into_t: Vec<usize> = (0..self.relations.len())
            .filter(|&r| self.relations[r].dst == t)
            .collect();
        if into_t.is_empty() {
            return Tensor::zeros([b, n, width], &h[t].device());
        }
        let mut inputs = fused::Inputs::default();
        let mut features: Vec<Option<usize>> = vec![None; h.len()];
        let mut feature = |inputs: &mut fused::Inputs, s: usize| {
            *features[s].get_or_insert_with(|| inputs.add(h[s].clone()))
        };
        let mut relations = Vec::new();
        for r in into_t {
            let rel = &self.relations[r];
            let Edges::Host(host) = &edges[r] else {
                unreachable!("checked by the caller")
            };
            let src = feature(&mut inputs, rel.src);
            let project = inputs.add(rel.project.weight.val());
            let attention = match (&rel.att_src, &rel.att_dst, &**host) {
                (_, _, HostEdges::SelfLoop { .. }) => None,
                (Some(a_src), Some(a_dst), _) => {
                    Some((inputs.add(a_src.val()), inputs.add(a_dst.val())))
                }
                _ => None,
            };
            relations.push(fused::RelationSpec {
                src,
                project,
                attention,
                edges: host.clone(),
            });
        }
        let dst = if relations.iter().any(|r| r.attention.is_some()) {
            let features = feature(&mut inputs, t);
            Some((features, inputs.add(self.project_dst[t].weight.val())))
        } else {
            None
        };
        fused::update(
            inputs,
            fused::Spec {
                heads: self.heads,
                shape: [b, n, width],
                dst,
                relations,
            },
        )
    }

    /// Per-head attention scores of every source and destination node,
    /// a_src . W_phi h_j ([B,Ns,H]) and a_dst . W h_i ([B,Nd,H]); None for HetGCN.
    fn scores(&self, rel: &Relation, h: &[Tensor<3>]) -> Option<(Tensor<3>, Tensor<3>)> {
        if !self.attention {
            return None;
        }
        let (a_dst, a_src) = (rel.att_dst.as_ref()?, rel.att_src.as_ref()?);
        let w_dst = self.project_dst.get(rel.dst)?;
        Some((
            apply(fold(&rel.project, a_src), h[rel.src].clone()),
            apply(fold(w_dst, a_dst), h[rel.dst].clone()),
        ))
    }

    /// A relation whose edges are every (destination, source) pair of a graph
    /// where `bias` is 0: masked softmax over sources, one batched matmul.
    fn dense(
        &self,
        rel: &Relation,
        h: &[Tensor<3>],
        values: Tensor<3>,
        bias: &Tensor<4>,
        has_in: &Tensor<3>,
    ) -> Tensor<3> {
        let logits = match self.scores(rel, h) {
            Some((s_src, s_dst)) => {
                let s_src = s_src.swap_dims(1, 2).unsqueeze_dim::<4>(2); // [B,H,1,Ns]
                let s_dst = s_dst.swap_dims(1, 2).unsqueeze_dim::<4>(3); // [B,H,Nd,1]
                leaky(s_dst + s_src) + bias.clone()
            }
            // HetGCN: equal logits on every edge, so the softmax is the mean over edges.
            None => bias.clone(),
        };
        let weights = softmax(logits, 3); // [B,H|1,Nd,Ns]
        let values = split_heads(values, self.heads); // [B,H,Ns,C]
        let out = if has_in.dims()[1] == 1 {
            // One destination (the decoder's g and val): a weighted sum, not B*H tiny matmuls.
            (weights.swap_dims(2, 3) * values).sum_dim(2)
        } else {
            weights.matmul(values)
        };
        // A destination without edges got a uniform softmax over non-edges: drop it.
        merge_heads(out) * has_in.clone()
    }
}

/// x [B, N, F] times w [F, W] as one [B*N, F] matmul (burn's linear may
/// keep the batch dimension: B small matmuls instead of one).
fn apply(w: Tensor<2>, x: Tensor<3>) -> Tensor<3> {
    let [b, n, f] = x.dims();
    let out = w.dims()[1];
    x.reshape([b * n, f]).matmul(w).reshape([b, n, out])
}

/// The attention vector folded into a projection, per head:
/// a_h . (W x)_h = (W_h a_h) . x, so W [F, H*C] and a [H, C] give [F, H].
fn fold(project: &Linear, a: &Param<Tensor<2>>) -> Tensor<2> {
    let w = project.weight.val();
    let [f, _] = w.dims();
    let [heads, c] = a.val().dims();
    (w.reshape([f, heads, c]) * a.val().unsqueeze_dim::<3>(0))
        .sum_dim(2)
        .reshape([f, heads])
}

/// [B, N, H*C] -> [B, H, N, C]
fn split_heads(x: Tensor<3>, heads: usize) -> Tensor<4> {
    let [b, n, w] = x.dims();
    x.reshape([b, n, heads, w / heads]).swap_dims(1, 2)
}

/// [B, H, N, C] -> [B, N, H*C]
fn merge_heads(x: Tensor<4>) -> Tensor<3> {
    let [b, h, n, c] = x.dims();
    x.swap_dims(1, 2).reshape([b, n, h * c])
}
