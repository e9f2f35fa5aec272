//! Batched forward in decisions/s at batch 1, 64 and 1024, and one
//! forward + backward + Adam step on a minibatch of 48, per device.
//! Run: `cargo bench -p policy --bench networks`; with
//! `SKYFLEET_BENCH_WGPU=1` the wgpu device is measured too.

use burn::optim::GradientsParams;

/// burn's CPU backend allocates a buffer for nearly every operation:
/// mimalloc serves those about a third faster than glibc here.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;
use burn::tensor::{Device, Tensor};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use policy::{Architecture, GraphBatch, PolicyNet};
use shm_schemas::{ObsBuffer, ObsReader};
use world::Config;
use world::observation::{ObsScratch, layout_for};
use world::world::{Decision, World};

fn observations(n: usize) -> Vec<ObsBuffer> {
    let cfg = Config::preset("train-oneshot").unwrap();
    let mut w = World::new(cfg.clone());
    let mut scratch = ObsScratch::default();
    let mut out = Vec::new();
    let mut episode = 0;
    while out.len() < n {
        w.reset(1, episode, 0);
        episode += 1;
        while let Some(d) = w.next_deciders() {
            let d = d.to_vec();
            for &v in &d {
                let mut b = ObsBuffer::new(layout_for(&cfg));
                w.observe(v, &mut b.writer(), &mut scratch);
                out.push(b);
            }
            let acts: Vec<_> = d
                .iter()
                .map(|&v| (v, Decision::Depot((v % 10) as u16)))
                .collect();
            w.apply(&acts).unwrap();
        }
    }
    out.truncate(n);
    out
}

/// The CPU always; wgpu with SKYFLEET_BENCH_WGPU=1 (on a software Vulkan
/// device one wgpu iteration takes up to seconds, too long for every test run).
fn devices() -> Vec<(&'static str, Device)> {
    let mut d = vec![("cpu", policy::device("cpu").unwrap())];
    if std::env::var_os("SKYFLEET_BENCH_WGPU").is_some() {
        d.push((
            "wgpu",
            policy::device("wgpu").expect("a build with --features gpu"),
        ));
    }
    d
}

fn forward(c: &mut Criterion) {
    let bufs = observations(1024);
    let obs: Vec<ObsReader<'_>> = bufs.iter().map(|b| b.reader().unwrap()).collect();
    let mut group = c.benchmark_group("forward");
    group.sample_size(10);
    for (name, dev) in devices() {
        let net = PolicyNet::new(Architecture::EncDecMasked, &dev);
        for batch in [1usize, 64, 1024] {
            group.throughput(Throughput::Elements(batch as u64));
            group.bench_function(format!("{name}/encdec-masked/batch-{batch}"), |b| {
                // Batch building and reading back included, as an agent does it.
                b.iter(|| policy::forward_observations(&net, &obs[..batch], &dev))
            });
        }
    }
    group.finish();
}

/// A loss on every output: the probabilities and the critic's value.
fn loss(net: &PolicyNet, batch: &GraphBatch) -> Tensor<1> {
    let out = net.forward(batch);
    out.log_probs.exp().sum() + out.value.powf_scalar(2.0).sum()
}

fn update(c: &mut Criterion) {
    let bufs = observations(48);
    let obs: Vec<ObsReader<'_>> = bufs.iter().map(|b| b.reader().unwrap()).collect();
    let mut group = c.benchmark_group("update");
    group.sample_size(10);
    for (name, dev) in devices() {
        let dev = dev.autodiff();
        let mut net = Some(PolicyNet::new(Architecture::EncDecMasked, &dev));
        let mut adam = policy::optim::adam(Default::default());
        let batch = GraphBatch::for_network(Architecture::EncDecMasked, &obs, &dev);
        group.throughput(Throughput::Elements(1));
        group.bench_function(format!("{name}/encdec-masked/minibatch-48"), |b| {
            b.iter(|| {
                policy::in_small_pool(|| {
                    let model = net.take().unwrap();
                    let grads =
                        GradientsParams::from_grads(loss(&model, &batch).backward(), &model);
                    net = Some(adam.step(1e-4, model, grads));
                })
            })
        });
    }
    // The same minibatch in two halves on the two cores (CPU only), for
    // SPEC's network and README's main job's.
    let dev = policy::device("cpu").unwrap().autodiff();
    for (name, arch) in [
        ("encdec-masked", Architecture::EncDecMasked),
        ("encdec-masked-ego", Architecture::EncDecMaskedEgo),
    ] {
        let halves: Vec<GraphBatch> = obs
            .chunks(obs.len() / 2)
            .map(|part| GraphBatch::for_network(arch, part, &dev))
            .collect();
        let mut net = Some(PolicyNet::new(arch, &dev));
        let mut adam = policy::optim::adam(Default::default());
        group.bench_function(format!("cpu/{name}/minibatch-48-in-2-parts"), |b| {
            b.iter(|| {
                policy::in_small_pool(|| {
                    let model = net.take().unwrap();
                    let grads = policy::train::minibatch_gradients(&model, &halves, loss);
                    net = Some(adam.step(1e-4, model, grads));
                })
            })
        });
    }
    group.finish();
}

criterion_group!(benches, forward, update);
criterion_main!(benches);
