//! The networks of the paper's appendix table, as SPEC fixes them.

use crate::batch::{
    DEPOT, EGO_WIDTHS, EXTRA_RELATIONS, EXTRA_SELF_LOOPS, Edges, FEATURES, GraphBatch, PAYLOAD,
    RELATIONS, SELF_LOOPS, VEHICLE,
};
use crate::layer::{HetLayer, leaky};
use burn::module::{Module, Param};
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
    /// Enc-Dec with self-loop relations and an ego -> depot relation
    /// ([`crate::batch::EXTRA_RELATIONS`]), not the paper's architecture.
    EncDecSelf,
    EncDecMaskedSelf,
    /// `-dself` that also reads each node's ego-relative inputs
    /// ([`GraphBatch::ego_features`]), not the paper's architecture.
    EncDecEgo,
    EncDecMaskedEgo,
    /// `-masked-ego` that, where the mask fell back (nothing the vehicle can
    /// carry at any depot in view, every depot in view), stays at its own
    /// depot: SPEC's free wait ([`GraphBatch::wait_mask`]). A network
    /// trained where some depot is always out of view never meets that
    /// state (docs/RESULTS.md, row 1); not the paper's architecture.
    EncDecMaskedEgoStay,
    /// `-ego` (no mask) that, where nothing in view is for the vehicle and
    /// it stands at a depot, stays there: the unmasked action space's wait
    /// without a penalty ([`GraphBatch::idle_mask`]), which PPO on each
    /// vehicle's own reward does not choose (docs/RESULTS.md, "Fig. 10's
    /// larger fleets and the one-shot gap"); elsewhere `-ego`'s choice. Not
    /// the paper's architecture.
    EncDecEgoStay,
}

impl Architecture {
    /// Every network, in wire-index order.
    pub const ALL: [Architecture; 10] = [
        Architecture::EncDec,
        Architecture::EncDecMasked,
        Architecture::HetGat,
        Architecture::HetGcn,
        Architecture::EncDecSelf,
        Architecture::EncDecMaskedSelf,
        Architecture::EncDecEgo,
        Architecture::EncDecMaskedEgo,
        Architecture::EncDecMaskedEgoStay,
        Architecture::EncDecEgoStay,
    ];
    pub const NAMES: [&'static str; 10] = [
        "hetgat-encdec",
        "hetgat-encdec-masked",
        "hetgat",
        "hetgcn",
        "hetgat-encdec-dself",
        "hetgat-encdec-masked-dself",
        "hetgat-encdec-ego",
        "hetgat-encdec-masked-ego",
        "hetgat-encdec-masked-ego-stay",
        "hetgat-encdec-ego-stay",
    ];

    pub fn from_name(name: &str) -> Option<Architecture> {
        Self::NAMES
            .iter()
            .position(|n| *n == name)
            .map(|i| Self::ALL[i])
    }

    pub fn name(self) -> &'static str {
        Self::NAMES[self as usize]
    }

    /// The Enc-Dec family (decoder, value on the val node).
    pub fn enc_dec(self) -> bool {
        !matches!(self, Architecture::HetGat | Architecture::HetGcn)
    }

    /// With the `-dself` relations.
    pub fn self_relations(self) -> bool {
        matches!(
            self,
            Architecture::EncDecSelf
                | Architecture::EncDecMaskedSelf
                | Architecture::EncDecEgo
                | Architecture::EncDecMaskedEgo
                | Architecture::EncDecMaskedEgoStay
                | Architecture::EncDecEgoStay
        )
    }

    /// Reads the ego-relative inputs beside the features.
    pub fn ego_inputs(self) -> bool {
        matches!(
            self,
            Architecture::EncDecEgo
                | Architecture::EncDecMaskedEgo
                | Architecture::EncDecMaskedEgoStay
                | Architecture::EncDecEgoStay
        )
    }

    /// Stays at its own depot by a rule (the `-stay` variants), reading
    /// [`GraphBatch::wait_mask`] or [`GraphBatch::idle_mask`].
    pub fn stays(self) -> bool {
        matches!(
            self,
            Architecture::EncDecMaskedEgoStay | Architecture::EncDecEgoStay
        )
    }

    /// The index that names the network on the wire (`WeightsHeader::arch`).
    pub fn index(self) -> u32 {
        self as u32
    }

    pub fn from_index(i: u32) -> Option<Architecture> {
        Self::ALL.get(i as usize).copied()
    }

    /// HetGAT and HetGCN are trained (and so act) with the mask, as the paper's baselines.
    pub fn masked(self) -> bool {
        !matches!(
            self,
            Architecture::EncDec
                | Architecture::EncDecSelf
                | Architecture::EncDecEgo
                | Architecture::EncDecEgoStay
        )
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
    /// `-dself` only: the depot score is the cosine of q_d and q_g times
    /// this learnt temperature (the paper's raw dot product starts some
    /// 1e-5 apart between depots, too flat to learn from).
    score_scale: Option<Param<Tensor<1>>>,
    /// The index of its [`Architecture`].
    kind: usize,
}

/// Log-probabilities over depots and the critic's value, for a batch.
pub struct PolicyOutput {
    /// [B, N_d]; masked and padding depots are far below every other.
    pub log_probs: Tensor<2>,
    /// `[B]`
    pub value: Tensor<1>,
}

/// Mean over present nodes: [B,N,F] with presence [B,N] -> [B,F].
fn masked_mean(x: Tensor<3>, present: Tensor<2>) -> Tensor<2> {
    let w = present.clone().unsqueeze_dim::<3>(2);
    let n = present.sum_dim(1).clamp_min(1.0); // [B,1]
    (x * w).sum_dim(1).squeeze_dim::<2>(1) / n
}

/// Forces each lazily initialised parameter to draw its values.
struct DrawInitialValues;

impl burn::module::ModuleVisitor for DrawInitialValues {
    fn visit_float<const N: usize>(&mut self, param: &Param<Tensor<N>>) {
        let _ = param.val();
    }
}

/// burn's CPU backend keeps one generator for the whole process: a network's
/// draws (and the seeding before them) hold this lock, so networks made on
/// several threads at once do not interleave their draws.
static DRAWS: std::sync::Mutex<()> = std::sync::Mutex::new(());

impl PolicyNet {
    /// A network with fresh initial weights from the device's generator.
    pub fn new(arch: Architecture, device: &Device) -> PolicyNet {
        let _turn = DRAWS.lock().unwrap_or_else(|e| e.into_inner());
        PolicyNet::build(arch, device)
    }

    /// A network whose initial weights follow from `seed` alone.
    pub fn seeded(arch: Architecture, device: &Device, seed: u64) -> PolicyNet {
        let _turn = DRAWS.lock().unwrap_or_else(|e| e.into_inner());
        device.seed(seed);
        PolicyNet::build(arch, device)
    }

    fn build(arch: Architecture, device: &Device) -> PolicyNet {
        let attention = arch != Architecture::HetGcn;
        let enc_dec = arch.enc_dec();
        let last = if enc_dec { [64, 64, 64] } else { [64, 1, 64] };
        let mut relations = RELATIONS.to_vec();
        let mut self_loops = SELF_LOOPS.to_vec();
        let mut decoder_relations = DECODER_RELATIONS.to_vec();
        let mut decoder_self_loops = DECODER_SELF_LOOPS.to_vec();
        if arch.self_relations() {
            relations.extend(EXTRA_RELATIONS);
            self_loops.extend(EXTRA_SELF_LOOPS);
            decoder_relations.push((D, D));
            decoder_self_loops.push(true);
        }
        let encoder_layer = |i: &[usize], o: &[usize], heads| {
            HetLayer::new(i, o, heads, &relations, &self_loops, attention, device)
        };
        let inputs = if arch.ego_inputs() {
            [0, 1, 2].map(|t| FEATURES[t] + EGO_WIDTHS[t])
        } else {
            FEATURES
        };
        let encoder = vec![
            encoder_layer(&inputs, &[32, 32, 32], 8),
            encoder_layer(&[32, 32, 32], &[32, 32, 32], 8),
            encoder_layer(&[32, 32, 32], &last, 1),
        ];
        let decoder_layer = |i: &[usize], o: &[usize], heads| {
            HetLayer::new(
                i,
                o,
                heads,
                &decoder_relations,
                &decoder_self_loops,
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
        let kind = arch as usize;
        let score_scale = arch
            .self_relations()
            .then(|| Param::from_tensor(Tensor::<1>::from_floats([10.0], device)));
        let net = PolicyNet {
            score_scale,
            encoder,
            decoder,
            value,
            kind,
        };
        // burn draws a parameter's initial values at its first use. The first
        // forward runs parts on several threads, so that order (and whatever
        // else drew from the generator meanwhile) would decide the weights;
        // drawing them all here, in declaration order, under the lock, makes
        // the seed alone decide.
        net.visit(&mut DrawInitialValues);
        net
    }

    pub fn architecture(&self) -> Architecture {
        Architecture::ALL[self.kind]
    }

    pub fn forward(&self, batch: &GraphBatch) -> PolicyOutput {
        let extra = self.architecture().self_relations();
        let encoder_edges: Vec<Edges> = if extra {
            batch
                .edges
                .iter()
                .chain(&batch.extra_edges)
                .cloned()
                .collect()
        } else {
            batch.edges.to_vec()
        };
        let decoder_edges: Vec<Edges> = if extra {
            batch
                .decoder_edges
                .iter()
                .chain([&batch.extra_edges[1]])
                .cloned()
                .collect()
        } else {
            batch.decoder_edges.to_vec()
        };
        let mut h: Vec<Tensor<3>> = if self.architecture().ego_inputs() {
            let ego = batch
                .ego_features
                .as_ref()
                .expect("an -ego network needs a batch with ego inputs (GraphBatch::for_network)");
            (0..3)
                .map(|t| Tensor::cat(vec![batch.features[t].clone(), ego[t].clone()], 2))
                .collect()
        } else {
            batch.features.to_vec()
        };
        for layer in &self.encoder {
            h = layer.forward(&h, &encoder_edges);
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
                x = layer.forward(&x, &decoder_edges);
            }
            let q_g = x[G].clone(); // [B,1,64]
            let q_d = x[D].clone(); // [B,Nd,64]
            let scores = match &self.score_scale {
                None => leaky((q_d * q_g).sum_dim(2).squeeze_dim::<2>(2)),
                Some(tau) => {
                    let norm =
                        |q: Tensor<3>| q.clone().powf_scalar(2.0).sum_dim(2).sqrt().clamp_min(1e-6);
                    let cos = (q_d.clone() * q_g.clone()).sum_dim(2) / (norm(q_d) * norm(q_g));
                    leaky(cos.squeeze_dim::<2>(2) * tau.val().unsqueeze_dim::<2>(0))
                }
            };
            let value = self.value.forward(x[VAL].clone().squeeze_dim::<2>(1));
            (scores, value)
        };
        let present = batch.present[DEPOT].clone();
        // A row with a wait allows only it; the others keep what they had.
        let only = |wait: &Option<Tensor<2>>, other: Tensor<2>| {
            let wait = wait.clone().expect(
                "a -stay network needs a batch with its wait masks (GraphBatch::for_network)",
            );
            let waits = wait.clone().sum_dim(1);
            (other * (-waits + 1.0) + wait) * present.clone()
        };
        let allowed = match self.architecture() {
            Architecture::EncDecMaskedEgoStay => only(&batch.wait_mask, batch.action_mask.clone()),
            Architecture::EncDecEgoStay => only(&batch.idle_mask, present.clone()),
            a if a.masked() => batch.action_mask.clone() * present,
            _ => present,
        };
        let logits = scores + (allowed - 1.0) * 1e9;
        PolicyOutput {
            log_probs: log_softmax(logits, 1),
            value: value.squeeze_dim::<1>(1),
        }
    }
}
