//! The world alone under the random policy on the training world, in
//! decisions per second (one core), observation building included.
//! Run: `cargo bench --bench world_step`.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use world::{Config, Controller, Runner};

const EPISODES: u64 = 200;

fn play(runner: &mut Runner, controller: &mut Controller) -> u64 {
    (0..EPISODES)
        .map(|e| runner.play(controller, e).decisions)
        .sum()
}

fn world_alone(c: &mut Criterion) {
    let mut group = c.benchmark_group("world");
    for (preset, policy) in [
        ("train-oneshot", "random"),
        ("table1-row2", "random"),
        ("table1-row2", "greedy"),
    ] {
        let cfg = Config::preset(preset).expect("a preset");
        let mut runner = Runner::new(&cfg, 7);
        let mut controller = Controller::baseline(policy).expect("a baseline");
        // Episodes are deterministic, so every iteration makes the same decisions.
        let decisions = play(&mut runner, &mut controller);
        group.throughput(Throughput::Elements(decisions));
        group.bench_function(format!("{preset}/{policy}/{EPISODES}-episodes"), |b| {
            b.iter(|| play(&mut runner, &mut controller))
        });
    }
    group.finish();
}

criterion_group!(benches, world_alone);
criterion_main!(benches);
