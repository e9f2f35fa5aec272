//! The update: epochs of shuffled minibatches over one window's samples,
//! each minibatch's gradient from parts on all cores, clipped, then Adam.

use crate::buffer::{Evaluated, Sample, reader};
use crate::config::TrainConfig;
use crate::gae::ValueNorm;
use crate::loss::{Coefficients, Part, Terms, one_hot, ppo_loss, vector};
use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::tensor::Device;
use policy::{Architecture, GraphBatch, PolicyNet};
use serde::{Deserialize, Serialize};

/// The trainer's state: the network, its optimiser and what it has done.
pub struct Ppo {
    pub arch: Architecture,
    pub net: PolicyNet,
    pub optim: ModuleOptimizer,
    /// The training device (autodiff).
    pub device: Device,
    pub config: TrainConfig,
    pub value_norm: Option<ValueNorm>,
    /// The version the network now is (0: the initialisation).
    pub version: u64,
    /// Decisions trained on so far (the learning-rate schedule's clock).
    pub decisions: u64,
    /// Seeds the minibatch shuffles.
    pub seed: u64,
    /// Parts each minibatch is split into (one per core on the CPU).
    pub parts: usize,
}

/// One part of a minibatch, before its graph batch is built.
#[derive(Clone, Copy)]
struct PartOf<'a> {
    samples: &'a [&'a Sample],
    targets: &'a [f32],
    advantages: &'a [f32],
    /// 1 / samples in the whole minibatch.
    scale: f32,
}

/// What one update did, averaged over its minibatches' samples.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    pub samples: usize,
    pub minibatches: usize,
    pub learning_rate: f64,
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub grad_norm: f64,
    /// 1 - Var(returns - values) / Var(returns), before the update.
    pub explained_variance: f64,
    /// max |log pi_learner - log pi_worker| over the window's decisions
    /// ([`crate::buffer::Batch::acting_log_prob_gap`]): sampling and
    /// training must agree about the network, up to rounding. (Runs before
    /// 2026-12-17 did not write it.)
    #[serde(default)]
    pub acting_log_prob_gap: f64,
}

fn mean_std(xs: &[f32]) -> (f32, f32) {
    let n = xs.len().max(1) as f32;
    let m = xs.iter().sum::<f32>() / n;
    let var = xs.iter().map(|x| (x - m) * (x - m)).sum::<f32>() / (n - 1.0).max(1.0);
    (m, var.sqrt())
}

/// CleanRL's per-minibatch advantage normalisation: (a - mean) / (std + 1e-8),
/// the standard deviation unbiased (n - 1), as torch's `std()`.
pub fn normalize_advantages(adv: &mut [f32]) {
    if adv.len() > 1 {
        let (m, s) = mean_std(adv);
        adv.iter_mut().for_each(|a| *a = (*a - m) / (s + 1e-8));
    }
}

impl Ppo {
    pub fn new(
        arch: Architecture,
        device: &Device,
        config: TrainConfig,
        init_seed: u64,
        seed: u64,
    ) -> Ppo {
        let device = device.clone().autodiff();
        let net = PolicyNet::seeded(arch, &device, init_seed);
        let parts = if policy::batch::on_cpu(&device) {
            std::thread::available_parallelism()
                .map_or(1, |n| n.get())
                .clamp(1, (config.minibatch / 8).max(1))
        } else {
            1
        };
        Ppo {
            arch,
            net,
            optim: policy::optim::adam(Default::default()),
            device,
            value_norm: config.value_norm.then(ValueNorm::default),
            config,
            version: 0,
            decisions: 0,
            seed,
            parts,
        }
    }

    /// The network without gradient tracking, for forward passes that no
    /// backward follows. On the autodiff device such a pass leaves its graph
    /// registered, and burn walks every registered graph after each backward:
    /// one pass a window made each update slower than the last (HetGCN's
    /// update went from 1.4 s to 19 s in 80 updates).
    pub fn inference(&self) -> (PolicyNet, Device) {
        (self.net.valid(), self.device.clone().without_autodiff())
    }

    /// For each block, the log-probability of its depot (0 where none is
    /// given) and the critic's output (in the space actions record values
    /// in), by the network as it is: [`WindowData::assemble`]'s `evaluate`.
    ///
    /// [`WindowData::assemble`]: crate::buffer::WindowData::assemble
    pub fn evaluate(&self, blocks: &[&Vec<u64>], depots: &[Option<u32>]) -> Vec<Evaluated> {
        let readers: Vec<_> = blocks.iter().map(|b| reader(b)).collect();
        let (net, device) = self.inference();
        let outputs = policy::forward_observations(&net, &readers, &device);
        let rows = outputs.iter().flat_map(|o| o.rows());
        rows.zip(depots)
            .map(|((log_probs, value), depot)| {
                (depot.map_or(0.0, |d| log_probs[d as usize]), value)
            })
            .collect()
    }

    fn part(arch: Architecture, d: &Device, of: &PartOf) -> Part {
        let PartOf {
            samples,
            targets,
            advantages,
            scale,
        } = *of;
        let readers: Vec<_> = samples.iter().map(|s| reader(&s.block)).collect();
        let batch = GraphBatch::for_network(arch, &readers, d);
        let depots = batch.nodes[policy::batch::DEPOT];
        Part {
            chosen: one_hot(
                &samples.iter().map(|s| s.depot).collect::<Vec<_>>(),
                depots,
                d,
            ),
            old_log_prob: vector(samples.iter().map(|s| s.log_prob).collect(), d),
            advantage: vector(advantages.to_vec(), d),
            target: vector(targets.to_vec(), d),
            old_value: vector(samples.iter().map(|s| s.value).collect(), d),
            batch,
            scale,
        }
    }

    /// One PPO update on a window's samples; the network becomes the next
    /// version. Run it on one thread's own pool ([`policy::in_small_pool`]),
    /// as the minibatch parts expect.
    pub fn update(&mut self, samples: &[Sample]) -> UpdateStats {
        let c = &self.config;
        let lr = c.learning_rate(self.decisions);
        let returns: Vec<f32> = samples.iter().map(|s| s.ret).collect();
        let mut stats = UpdateStats {
            samples: samples.len(),
            learning_rate: lr,
            ..UpdateStats::default()
        };
        if samples.is_empty() {
            return stats;
        }
        {
            let real: Vec<f32> = samples
                .iter()
                .map(|s| {
                    self.value_norm
                        .as_ref()
                        .map_or(s.value, |n| n.denormalize(s.value))
                })
                .collect();
            let resid: Vec<f32> = returns.iter().zip(&real).map(|(r, v)| r - v).collect();
            let (_, sr) = mean_std(&returns);
            let (_, se) = mean_std(&resid);
            stats.explained_variance = if sr > 0.0 {
                1.0 - (se * se / (sr * sr)) as f64
            } else {
                0.0
            };
        }
        if let Some(n) = &mut self.value_norm {
            n.update(&returns);
        }
        let targets: Vec<f32> = returns
            .iter()
            .map(|&r| self.value_norm.as_ref().map_or(r, |n| n.normalize(r)))
            .collect();
        let coefs = Coefficients {
            clip: c.clip,
            value: c.value_coef,
            entropy: c.entropy_coef_for(self.arch),
            clip_value_loss: c.clip_value_loss,
        };
        let mut terms = Terms::default();
        let mut order: Vec<usize> = (0..samples.len()).collect();
        let mut grad_norm = 0.0f64;
        for epoch in 0..c.epochs {
            // A keyed shuffle: the same run gives the same minibatches.
            for i in (1..order.len()).rev() {
                let k = world::keyed::key(&[
                    self.seed,
                    0x5050_4f00,
                    self.version,
                    epoch as u64,
                    i as u64,
                ]);
                order.swap(i, (k % (i as u64 + 1)) as usize);
            }
            for mb in order.chunks(c.minibatch) {
                crate::alive::beat();
                let mut adv: Vec<f32> = mb.iter().map(|&i| samples[i].advantage).collect();
                if c.advantage_norm {
                    normalize_advantages(&mut adv);
                }
                let tg: Vec<f32> = mb.iter().map(|&i| targets[i]).collect();
                let refs: Vec<&Sample> = mb.iter().map(|&i| &samples[i]).collect();
                let scale = 1.0 / mb.len() as f32;
                let n_parts = self.parts.min(mb.len()).max(1);
                let size = mb.len().div_ceil(n_parts);
                let parts: Vec<PartOf> = (0..mb.len())
                    .step_by(size)
                    .map(|a| {
                        let b = (a + size).min(mb.len());
                        PartOf {
                            samples: &refs[a..b],
                            targets: &tg[a..b],
                            advantages: &adv[a..b],
                            scale,
                        }
                    })
                    .collect();
                // Each part's graph batch is built on the thread that runs it.
                let (arch, device) = (self.arch, &self.device);
                let (mut grads, part_terms) =
                    policy::train::minibatch_gradients_with(&self.net, &parts, |net, of| {
                        ppo_loss(net, &Ppo::part(arch, device, of), coefs)
                    });
                part_terms.iter().for_each(|t| terms.add(t));
                grad_norm +=
                    policy::train::clip_global_norm(&self.net, &mut grads, c.max_grad_norm) as f64;
                self.net = self.optim.step(lr, self.net.clone(), grads);
                stats.minibatches += 1;
            }
        }
        let n = terms.samples.max(1) as f64;
        stats.policy_loss = terms.policy_loss / n;
        stats.value_loss = terms.value_loss / n;
        stats.entropy = terms.entropy / n;
        stats.approx_kl = terms.approx_kl / n;
        stats.clip_fraction = terms.clipped as f64 / n;
        stats.grad_norm = grad_norm / stats.minibatches.max(1) as f64;
        self.decisions += samples.len() as u64;
        self.version += 1;
        stats
    }
}
