//! The networks of the paper's appendix table, as SPEC fixes them.

use crate::batch::{DEPOT, GraphBatch, PAYLOAD, RELATIONS, SELF_LOOPS, VEHICLE};
use crate::layer::{HetLayer, leaky};
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::log_softmax;
use burn::tensor::{Device, Tensor};

/// Which network, and whether the rebalancing mask applies.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Architecture {
    EncDec,
    EncDecMasked,
    HetGat,
    HetGcn,
}

impl Architecture {
    pub const NAMES: [&'static str; 4] =
        ["hetgat-encdec", "hetgat-encdec-masked", "hetgat", "hetgcn"];

    pub fn from_name(name: &str) -> Option<Architecture> {
        match name {
            "hetgat-encdec" => Some(Architecture::EncDec),
            "hetgat-encdec-masked" => Some(Architecture::EncDecMasked),
            "hetgat" => Some(Architecture::HetGat),
            "hetgcn" => Some(Architecture::HetGcn),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Architecture::EncDec => "hetgat-encdec",
            Architecture::EncDecMasked => "hetgat-encdec-masked",
            Architecture::HetGat => "hetgat",
            Architecture::HetGcn => "hetgcn",
        }
    }

    /// HetGAT and HetGCN are trained (and so act) with the mask, as the paper's baselines.
    pub fn masked(self) -> bool {
        !matches!(self, Architecture::EncDec)
    }
}

/// Decoder node types and relations (Algorithm 2).
const G: usize = 0;
const D: usize = 1;
const VAL: usize = 2;
const DECODER_RELATIONS: [(usize, usize); 4] = [(G, VAL), (D, G), (D, VAL), (D, D)];
/// g -> val is one edge: its softmax is 1.
const DECODER_SELF_LOOPS: [bool; 4] = [true, false, false, false];

#[derive(Module, Debug)]
struct ValueHead {
    l1: Linear,
    l2: Linear,
    out: Linear,
}

impl ValueHead {
    fn new(d_in: usize, device: &Device) -> ValueHead {
        ValueHead {
            l1: LinearConfig::new(d_in, 64).init(device),
            l2: LinearConfig::new(64, 64).init(device),
            out: LinearConfig::new(64, 1).init(device),
        }
    }
    fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let x = leaky(self.l1.forward(x));
        let x = leaky(self.l2.forward(x));
        self.out.forward(x)
    }
}

/// The policy network: encoder, and for Enc-Dec the decoder; a value head.
#[derive(Module, Debug)]
pub struct PolicyNet {
    encoder: Vec<HetLayer>,
    decoder: Vec<HetLayer>,
    value: ValueHead,
    /// 0 Enc-Dec, 1 Enc-Dec masked, 2 HetGAT, 3 HetGCN.
    kind: usize,
}

/// Log-probabilities over depots and the critic's value, for a batch.
pub struct PolicyOutput {
    /// [B, N_d]; masked and padding depots are far below every other.
    pub log_probs: Tensor<2>,
    /// [B]
    pub value: Tensor<1>,
}

/// Mean over present nodes: [B,N,F] with presence [B,N] -> [B,F].
fn masked_mean(x: Tensor<3>, present: Tensor<2>) -> Tensor<2> {
    let w = present.clone().unsqueeze_dim::<3>(2);
    let n = present.sum_dim(1).clamp_min(1.0); // [B,1]
    (x * w).sum_dim(1).squeeze_dim::<2>(1) / n
}

impl PolicyNet {
    pub fn new(arch: Architecture, device: &Device) -> PolicyNet {
        let attention = arch != Architecture::HetGcn;
        let enc_dec = matches!(arch, Architecture::EncDec | Architecture::EncDecMasked);
        let last = if enc_dec { [64, 64, 64] } else { [64, 1, 64] };
        let encoder_layer = |i: &[usize], o: &[usize], heads| {
            HetLayer::new(i, o, heads, &RELATIONS, &SELF_LOOPS, attention, device)
        };
        let encoder = vec![
            encoder_layer(&[5, 4, 4], &[32, 32, 32], 8),
            encoder_layer(&[32, 32, 32], &[32, 32, 32], 8),
            encoder_layer(&[32, 32, 32], &last, 1),
        ];
        let decoder_layer = |i: &[usize], o: &[usize], heads| {
            HetLayer::new(
                i,
                o,
                heads,
                &DECODER_RELATIONS,
                &DECODER_SELF_LOOPS,
                true,
                device,
            )
        };
        let decoder = if enc_dec {
            vec![
                decoder_layer(&[192, 64, 32], &[48, 48, 48], 8),
                decoder_layer(&[48, 48, 48], &[64, 64, 64], 1),
            ]
        } else {
            Vec::new()
        };
        // Enc-Dec: fc_val on the val node (64); baselines: on [mean v, mean p] (128).
        let value = ValueHead::new(if enc_dec { 64 } else { 128 }, device);
        let kind = match arch {
            Architecture::EncDec => 0,
            Architecture::EncDecMasked => 1,
            Architecture::HetGat => 2,
            Architecture::HetGcn => 3,
        };
        PolicyNet {
            encoder,
            decoder,
            value,
            kind,
        }
    }

    pub fn architecture(&self) -> Architecture {
        [
            Architecture::EncDec,
            Architecture::EncDecMasked,
            Architecture::HetGat,
            Architecture::HetGcn,
        ][self.kind]
    }

    pub fn forward(&self, batch: &GraphBatch) -> PolicyOutput {
        let mut h: Vec<Tensor<3>> = batch.features.to_vec();
        for layer in &self.encoder {
            h = layer.forward(&h, &batch.edges);
        }
        let [b, _] = batch.action_mask.dims();
        let device = batch.action_mask.device();
        let (scores, value) = if self.decoder.is_empty() {
            let scores = h[DEPOT].clone().squeeze_dim::<2>(2); // [B,Nd]
            let pooled = Tensor::cat(
                vec![
                    masked_mean(h[VEHICLE].clone(), batch.present[VEHICLE].clone()),
                    masked_mean(h[PAYLOAD].clone(), batch.present[PAYLOAD].clone()),
                ],
                1,
            );
            (scores, self.value.forward(pooled))
        } else {
            let g = Tensor::cat(
                (0..3)
                    .map(|t| masked_mean(h[t].clone(), batch.present[t].clone()))
                    .collect(),
                1,
            )
            .unsqueeze_dim::<3>(1); // [B,1,192]
            let d = h[DEPOT].clone(); // [B,Nd,64]
            let val = Tensor::<3>::zeros([b, 1, 32], &device);
            let mut x = vec![g, d, val];
            for layer in &self.decoder {
                x = layer.forward(&x, &batch.decoder_edges);
            }
            let q_g = x[G].clone(); // [B,1,64]
            let q_d = x[D].clone(); // [B,Nd,64]
            let scores = leaky((q_d * q_g).sum_dim(2).squeeze_dim::<2>(2));
            let value = self.value.forward(x[VAL].clone().squeeze_dim::<2>(1));
            (scores, value)
        };
        let allowed = if self.architecture().masked() {
            batch.action_mask.clone() * batch.present[DEPOT].clone()
        } else {
            batch.present[DEPOT].clone()
        };
        let logits = scores + (allowed - 1.0) * 1e9;
        PolicyOutput {
            log_probs: log_softmax(logits, 1),
            value: value.squeeze_dim::<1>(1),
        }
    }
}
