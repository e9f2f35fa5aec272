//! One heterogeneous graph layer over dense, padded relations.
//!
//! HetGAT (SPEC "Policies"): for relation phi from type s to type t, the
//! source is projected by W_phi, the destination by its type's W; attention
//! logits LeakyReLU(a_phi . [W h_i || W_phi h_j]) are soft-maxed over the
//! incoming edges of that relation; the weighted sum goes through LeakyReLU;
//! a node's output is the mean over the relations that end at its type.
//! Heads are concatenated, each of width = layer width / heads. HetGCN is the
//! same layer with the attention replaced by the mean over incoming edges.

use burn::module::{Module, Param};
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::tensor::activation::{leaky_relu, softmax};
use burn::tensor::{Device, Tensor};

pub const SLOPE: f64 = 0.2;

#[derive(Module, Debug)]
pub struct Relation {
    /// W_phi: source features into the destination type's width.
    project: Linear,
    /// The attention vector a_phi, split into its destination and source halves: [heads, width/heads].
    att_dst: Option<Param<Tensor<2>>>,
    att_src: Option<Param<Tensor<2>>>,
    src: usize,
    dst: usize,
    /// Only self edges (depends): a softmax over one edge is 1, so the
    /// message is the projection itself, with no attention to compute.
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

    /// `h[t]`: [B, N_t, F_t]; `adjacency[r]`: [B, N_dst, N_src] for relation r.
    pub fn forward(&self, h: &[Tensor<3>], adjacency: &[Tensor<3>]) -> Vec<Tensor<3>> {
        let heads = self.heads;
        let dst_proj: Vec<Option<Tensor<4>>> = (0..h.len())
            .map(|t| {
                self.project_dst
                    .get(t)
                    .map(|w| split_heads(w.forward(h[t].clone()), heads))
            })
            .collect();
        let mut sums: Vec<Option<Tensor<3>>> = vec![None; h.len()];
        let mut counts = vec![0usize; h.len()];
        for (r, rel) in self.relations.iter().enumerate() {
            let message = if rel.self_loop {
                // Each node's one edge to itself (row sums are 1 for present nodes).
                let present = adjacency[r].clone().sum_dim(2); // [B,N,1]
                leaky_relu(rel.project.forward(h[rel.src].clone()) * present, SLOPE)
            } else {
                self.attend(rel, &dst_proj, &h[rel.src], &adjacency[r])
            };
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

    /// One relation's message into its destination nodes: [B, N_dst, W].
    fn attend(
        &self,
        rel: &Relation,
        dst_proj: &[Option<Tensor<4>>],
        h_src: &Tensor<3>,
        adjacency: &Tensor<3>,
    ) -> Tensor<3> {
        let heads = self.heads;
        let src = split_heads(rel.project.forward(h_src.clone()), heads); // [B,H,Ns,C]
        let adj = adjacency.clone().unsqueeze_dim::<4>(1); // [B,1,Nd,Ns]
        let weights = match (&rel.att_dst, &rel.att_src, &dst_proj[rel.dst]) {
            (Some(a_dst), Some(a_src), Some(dst)) if self.attention => {
                let s_src = score(&src, a_src).swap_dims(2, 3); // [B,H,1,Ns]
                let s_dst = score(dst, a_dst); // [B,H,Nd,1]
                let logits = leaky_relu(s_dst + s_src, SLOPE);
                // Non-edges far below any logit; rows without edges then weigh nothing.
                let logits = logits + (adj.clone() - 1.0) * 1e9;
                softmax(logits, 3) * adj
            }
            _ => {
                let degree = adj.clone().sum_dim(3).clamp_min(1.0);
                adj / degree
            }
        };
        leaky_relu(merge_heads(weights.matmul(src)), SLOPE)
    }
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

/// a . x per head: [B,H,N,C] x [H,C] -> [B,H,N,1]
fn score(x: &Tensor<4>, a: &Param<Tensor<2>>) -> Tensor<4> {
    let [h, c] = a.val().dims();
    (x.clone() * a.val().reshape([1, h, 1, c])).sum_dim(3)
}
