//! The smallest agent that plugs into `skyfleet rollout --agent-cmd`: it
//! joins its shard as docs/protocol.md says, reads every observation block
//! in place and answers with the `random` baseline's choice (the k-th
//! unmasked depot, k from the decision's key), so a run with it gives
//! exactly `skyfleet eval --policy random`'s metrics.

use iceoryx2::prelude::*;
use shm_schemas::run::{self, ACTION_WORDS, EVENT_ACTIONS_READY, EVENT_STOP, Hello};
use shm_schemas::transport::{self, ctx as e};
use shm_schemas::{ActionRecord, LAYOUT_HASH, ObsReader, SCHEMA_VERSION};
use std::time::Duration;

/// The value after `name` (the launcher appends `--run-id R --shard S`).
fn flag(name: &str) -> Result<String, Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let i = args.iter().position(|a| a == name);
    i.and_then(|i| args.get(i + 1).cloned())
        .ok_or_else(|| format!("{name} VALUE missing").into())
}

/// The random baseline: uniform over the depots the mask leaves open.
fn choose(obs: &ObsReader<'_>, seed: u64) -> u32 {
    let mask = obs.action_mask();
    let mut open: Vec<usize> = (0..mask.len()).filter(|&d| mask[d] != 0).collect();
    if open.is_empty() {
        open = (0..mask.len()).collect();
    }
    let h = obs.header();
    let key = world::decision_key(seed, h.episode, h.vehicle, h.decision);
    open[world::keyed::index(key, open.len())] as u32
}

/// Errors as sentences (their Display), as the other binaries print them.
fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("rust-agent: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run() -> Result<(), Box<dyn std::error::Error>> {
    let run_id = flag("--run-id")?;
    let shard: u32 = flag("--shard")?
        .parse()
        .map_err(|e| format!("--shard: {e}"))?;
    let node = transport::node(&run::agent_node(&run_id, shard))?;
    // 1. The run's metadata; refuse a daemon of another layout.
    let meta = transport::read_meta(&node, &run_id, Duration::from_millis(run::HELLO_TIMEOUT_MS))?;
    let (theirs, hash) = (meta.schema_version, meta.layout_hash);
    if let Some(why) = run::check_schema(SCHEMA_VERSION, LAYOUT_HASH, theirs, hash) {
        return Err(format!("refused to join: {why}").into());
    }
    // 2. The shard's four services and their ports, then the hello.
    let obs = transport::open_words(&node, &run::obs_service(&run_id, shard))?;
    let actions = transport::open_words(&node, &run::actions_service(&run_id, shard))?;
    let ready = transport::open_event(&node, &run::obs_ready_event(&run_id, shard))?;
    let answered = transport::open_event(&node, &run::actions_ready_event(&run_id, shard))?;
    let sub = obs.subscriber_builder().create().map_err(e("obs"))?;
    let most = obs.static_config().subscriber_max_borrowed_samples();
    let publisher = actions.publisher_builder();
    let publisher = publisher.initial_max_slice_len(most * ACTION_WORDS);
    let publisher = publisher.create().map_err(e("actions"))?;
    let listener = ready.listener_builder().create().map_err(e("obs-ready"))?;
    let notifier = answered
        .notifier_builder()
        .create()
        .map_err(e("actions-ready"))?;
    let _hello = transport::send_hello(&node, &Hello::new(&run_id, shard, "rust-agent"))?;
    // 3. Play: on each wake-up answer every pending block in one batch.
    let mut daemon = transport::DaemonWatch::open(&node, &run_id)?;
    let mut stop = false;
    while !stop {
        let wake = |a: EventActivation| stop |= a.id.as_value() == EVENT_STOP;
        transport::wait_events(&listener, Duration::from_millis(100), wake)?;
        let mut records = Vec::new();
        while let Some(sample) = sub.receive().map_err(e("obs"))? {
            let obs = ObsReader::new(bytemuck::cast_slice(sample.payload()))?;
            records.push(ActionRecord::answering(
                obs.header(),
                choose(&obs, meta.seed),
            ));
        }
        if records.is_empty() {
            // Gone from the node list, or alive and not beating: leave.
            daemon.check(&listener, &mut stop)?;
        }
        if !records.is_empty() {
            let words: &[u64] = bytemuck::cast_slice(&records);
            let loan = publisher
                .loan_slice_uninit(words.len())
                .map_err(e("loan"))?;
            loan.write_from_fn(|i| words[i]).send().map_err(e("send"))?;
            let id = EventId::new(EVENT_ACTIONS_READY);
            notifier
                .notify_with_custom_event_id(id)
                .map_err(e("notify"))?;
        }
    }
    Ok(())
}
