//! agent-worker: the policy side of a multi-process rollout. It reads the
//! run's metadata and checks the schema, greets the daemon, then, each time
//! its shard's observations are ready, reads every pending one in place,
//! decides for all of them in one batch and sends one batch of actions back.
//!
//! A library beside the binary so that a test agent can wrap the same loop
//! ([`Tamper`]; `tests/support/rogue_agent.rs`) while the shipped agent carries
//! no test hook.

use iceoryx2::prelude::*;
use shm_schemas::run::{self, EVENT_ACTIONS_READY, EVENT_STOP, Hello, RunMeta};
use shm_schemas::transport::{self, Liveness};
use shm_schemas::{ActionRecord, LAYOUT_HASH, ObsReader, SCHEMA_VERSION};
use std::time::{Duration, Instant};
use world::{ActionChoice, decision_key};

/// Why an agent-worker stopped serving its shard.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// The policy named cannot be made (unknown device, weights that do not load, ...).
    #[error(transparent)]
    Policy(#[from] policy::registry::PolicyError),
    #[error(transparent)]
    Transport(#[from] transport::TransportError),
    /// The daemon went away or fell silent while the agent waited for work.
    #[error("{0}; exiting")]
    DaemonLost(#[source] transport::TransportError),
    #[error("refused to join run {run_id}: {why}")]
    Schema { run_id: String, why: String },
    #[error("run {run_id} trains a network, but this agent plays `{policy}`")]
    NotANetwork { run_id: String, policy: String },
    #[error("shard {shard} does not exist: the run has {shards} shards")]
    NoShard { shard: u32, shards: u32 },
    #[error("the learner's weights: {0}")]
    Weights(#[from] shm_schemas::training::WeightsMessageError),
    #[error(transparent)]
    Load(#[from] policy::weights::FlatError),
    #[error("observations ask for policy version {wanted}, the learner is at {at}")]
    VersionAhead { wanted: u64, at: u64 },
    #[error("the learner is gone while version {wanted} was awaited")]
    LearnerGone { wanted: u64 },
    #[error("policy version {wanted} did not come within {} s", .waited.as_secs())]
    VersionLate { wanted: u64, waited: Duration },
    /// A wrapping agent's own hook failed ([`Tamper::greeted`]).
    #[error(transparent)]
    Hook(Box<dyn std::error::Error + Send + Sync>),
}

/// Which shard of which run, and the policy that plays it.
#[derive(clap::Args, Clone, Debug)]
pub struct WorkerArgs {
    #[arg(long)]
    pub run_id: String,
    #[arg(long)]
    pub shard: u32,
    #[arg(long, value_enum, default_value = "greedy")]
    pub policy: policy::PolicyName,
    #[command(flatten)]
    pub net: policy::NetArgs,
    /// Spin instead of sleeping on events (benchmarks only).
    #[arg(long)]
    pub busy_poll: bool,
    /// Benchmarks of the training windows only: a fixed policy (random,
    /// greedy) answers a training run, each answer stamped with the version
    /// its observation asks for. A learner would train on another policy's
    /// samples, so without this flag such an agent is refused.
    #[arg(long)]
    pub fixed_in_training: bool,
}

/// What a wrapping agent may change of what [`serve`] says. The shipped
/// agent plays [`Honest`], whose calls compile to nothing.
pub trait Tamper {
    /// The hello, before it is sent.
    fn hello(&mut self, _hello: &mut Hello) {}
    /// Called once the hello is out, before the first observation is read.
    fn greeted(
        &mut self,
        _node: &Node<transport::Ipc>,
    ) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
        Ok(())
    }
    /// A batch of actions, before it is sent.
    fn actions(&mut self, _records: &mut Vec<ActionRecord>, _meta: &RunMeta) {}
}

/// Changes nothing.
pub struct Honest;

impl Tamper for Honest {}

/// A network whose weights can change (a new policy version), or any other policy.
// One value per process: its size does not matter.
#[allow(clippy::large_enum_variant)]
enum Acting {
    Net(policy::NetPolicy),
    Fixed(Box<dyn world::Policy>),
}

impl Acting {
    fn new(args: &WorkerArgs) -> Result<Acting, WorkerError> {
        Ok(match args.policy.architecture() {
            Some(arch) => Acting::Net(args.net.network(arch)?),
            None => Acting::Fixed(args.net.posg(args.policy)?),
        })
    }
    fn policy(&mut self) -> &mut dyn world::Policy {
        match self {
            Acting::Net(n) => n,
            Acting::Fixed(p) => p.as_mut(),
        }
    }
}

/// In a training run: the learner's weights, swapped in as each
/// observation asks for its version.
struct WeightsFollower {
    _service: transport::BytesService,
    sub: transport::BytesSubscriber,
    learner: [String; 1],
    version: Option<u64>,
}

impl WeightsFollower {
    fn open(node: &Node<transport::Ipc>, run_id: &str) -> Result<WeightsFollower, WorkerError> {
        let learner = [run::learner_node(run_id)];
        let service = transport::open_bytes_waiting(
            node,
            &run::weights_service(run_id),
            Duration::from_millis(run::PEER_START_MS),
            || transport::liveness(&learner)[0] == Liveness::Alive,
        )?;
        let sub = service
            .subscriber_builder()
            .create()
            .map_err(transport::ctx("weights subscriber"))?;
        Ok(WeightsFollower {
            _service: service,
            sub,
            learner,
            version: None,
        })
    }

    /// Makes `net` version `wanted`, waiting for the learner to publish it.
    fn ensure(
        &mut self,
        node: &Node<transport::Ipc>,
        net: &mut policy::NetPolicy,
        wanted: u64,
    ) -> Result<(), WorkerError> {
        let t0 = Instant::now();
        let mut last_look = Instant::now();
        while self.version != Some(wanted) {
            if let Some(sample) = self
                .sub
                .receive()
                .map_err(transport::ctx("receiving weights"))?
            {
                let (h, flat) = shm_schemas::training::decode_weights(sample.payload())?;
                if h.version > wanted {
                    return Err(WorkerError::VersionAhead {
                        wanted,
                        at: h.version,
                    });
                }
                if h.version == wanted {
                    net.load_flat(h.arch, &flat)?;
                    self.version = Some(wanted);
                }
                continue;
            }
            if last_look.elapsed() > Duration::from_millis(run::LOOK_MS) {
                last_look = Instant::now();
                if transport::liveness(&self.learner)[0] != Liveness::Alive {
                    return Err(WorkerError::LearnerGone { wanted });
                }
            }
            let waited = Duration::from_millis(run::VERSION_WAIT_MS);
            if t0.elapsed() > waited {
                return Err(WorkerError::VersionLate { wanted, waited });
            }
            transport::pause(node, Duration::from_micros(200))?;
        }
        Ok(())
    }
}

/// The shard's ports: observations in, actions out, their events.
struct ShardPorts {
    sub: transport::WordsSubscriber,
    publisher: transport::WordsPublisher,
    listener: transport::EventListener,
    notifier: transport::EventNotifier,
    /// The most observations a batch can hold (the samples one may borrow).
    max_batch: usize,
    /// Declared last, so they outlive the ports above.
    _services: (
        transport::WordsService,
        transport::WordsService,
        transport::EventService,
        transport::EventService,
    ),
}

impl ShardPorts {
    fn open(
        node: &Node<transport::Ipc>,
        run_id: &str,
        shard: u32,
    ) -> Result<ShardPorts, WorkerError> {
        let obs = transport::open_words(node, &run::obs_service(run_id, shard))?;
        let actions = transport::open_words(node, &run::actions_service(run_id, shard))?;
        let obs_ready = transport::open_event(node, &run::obs_ready_event(run_id, shard))?;
        let actions_ready = transport::open_event(node, &run::actions_ready_event(run_id, shard))?;
        let sub = obs
            .subscriber_builder()
            .create()
            .map_err(transport::ctx("observation subscriber"))?;
        let max_batch = obs.static_config().subscriber_max_borrowed_samples();
        let publisher = transport::action_publisher(&actions, max_batch)?;
        let listener = obs_ready
            .listener_builder()
            .create()
            .map_err(transport::ctx("obs-ready listener"))?;
        let notifier = actions_ready
            .notifier_builder()
            .create()
            .map_err(transport::ctx("actions-ready notifier"))?;
        Ok(ShardPorts {
            sub,
            publisher,
            listener,
            notifier,
            max_batch,
            _services: (obs, actions, obs_ready, actions_ready),
        })
    }

    /// One batch of action records, and the event that says so.
    fn send(&self, records: &[ActionRecord]) -> Result<(), WorkerError> {
        let words: &[u64] = bytemuck::cast_slice(records);
        let sample = self
            .publisher
            .loan_slice_uninit(words.len())
            .map_err(transport::ctx("loaning actions"))?;
        let sample = sample.write_from_fn(|i| words[i]);
        sample.send().map_err(transport::ctx("sending actions"))?;
        self.notifier
            .notify_with_custom_event_id(EventId::new(EVENT_ACTIONS_READY))
            .map_err(transport::ctx("notifying actions-ready"))?;
        Ok(())
    }
}

/// The run's metadata, checked: its schema, the shard, and (a training
/// run) that this agent plays a network, whose weights it then follows.
fn join(
    args: &WorkerArgs,
    node: &Node<transport::Ipc>,
    acting: &Acting,
) -> Result<(RunMeta, Option<WeightsFollower>), WorkerError> {
    let meta = transport::read_meta(
        node,
        &args.run_id,
        Duration::from_millis(run::HELLO_TIMEOUT_MS),
    )?;
    let follower = if meta.trains && args.fixed_in_training && matches!(acting, Acting::Fixed(_)) {
        None
    } else if meta.trains {
        if !matches!(acting, Acting::Net(_)) {
            return Err(WorkerError::NotANetwork {
                run_id: meta.run_id,
                policy: args.policy.to_string(),
            });
        }
        Some(WeightsFollower::open(node, &args.run_id)?)
    } else {
        None
    };
    if let Some(why) = run::check_schema(
        SCHEMA_VERSION,
        LAYOUT_HASH,
        meta.schema_version,
        meta.layout_hash,
    ) {
        return Err(WorkerError::Schema {
            run_id: meta.run_id,
            why,
        });
    }
    if args.shard >= meta.shards {
        return Err(WorkerError::NoShard {
            shard: args.shard,
            shards: meta.shards,
        });
    }
    Ok((meta, follower))
}

/// Plays `args.shard` of run `args.run_id` until the daemon says stop;
/// returns the decisions answered.
pub fn serve(args: &WorkerArgs, tamper: &mut impl Tamper) -> Result<u64, WorkerError> {
    let mut acting = Acting::new(args)?;
    let node = transport::node(&run::agent_node(&args.run_id, args.shard))?;
    let (meta, mut follower) = join(args, &node, &acting)?;
    let ports = ShardPorts::open(&node, &args.run_id, args.shard)?;
    let max_batch = ports.max_batch;

    let agent = format!("agent-worker {}", args.policy);
    let mut hello = Hello::new(&args.run_id, args.shard, &agent);
    tamper.hello(&mut hello);
    let _hello = transport::send_hello(&node, &hello)?;
    tamper.greeted(&node).map_err(WorkerError::Hook)?;

    let mut daemon = transport::DaemonWatch::open(&node, &args.run_id)?;
    let mut decisions = 0u64;
    let mut samples = Vec::with_capacity(max_batch);
    let mut draws = Vec::with_capacity(max_batch);
    let mut choices: Vec<ActionChoice> = Vec::with_capacity(max_batch);
    let mut stop = false;
    while !stop {
        if args.busy_poll {
            let _ = ports
                .listener
                .try_wait(|e| stop |= e.id.as_value() == EVENT_STOP);
        } else {
            transport::wait_events(&ports.listener, Duration::from_millis(100), |e| {
                stop |= e.id.as_value() == EVENT_STOP
            })?;
        }
        transport::pause(&node, Duration::ZERO)?;
        while samples.len() < max_batch {
            match ports
                .sub
                .receive()
                .map_err(transport::ctx("receiving observations"))?
            {
                Some(s) => samples.push(s),
                None => break,
            }
        }
        if samples.is_empty() {
            daemon
                .check(&ports.listener, &mut stop)
                .map_err(WorkerError::DaemonLost)?;
            continue;
        }
        let mut readers = Vec::with_capacity(samples.len());
        for s in &samples {
            match ObsReader::new(bytemuck::cast_slice(s.payload())) {
                Ok(r) => readers.push(r),
                Err(e) => eprintln!(
                    "agent-worker shard {}: skipped an observation: {e}",
                    args.shard
                ),
            }
        }
        draws.clear();
        draws.extend(readers.iter().map(|r| {
            let h = r.header();
            decision_key(meta.seed, h.episode, h.vehicle, h.decision)
        }));
        let mut version = 0u32;
        if let (Some(f), Acting::Net(net)) = (&mut follower, &mut acting)
            && let Some(r) = readers.first()
        {
            version = r.header().policy_version;
            f.ensure(&node, net, version as u64)?;
        } else if meta.trains
            && let Some(r) = readers.first()
        {
            // A fixed policy in a training run (--fixed-in-training).
            version = r.header().policy_version;
        }
        acting.policy().act_batch(&readers, &draws, &mut choices);
        let mut records: Vec<ActionRecord> = readers
            .iter()
            .zip(&choices)
            .map(|(r, c)| {
                ActionRecord::chosen(r.header(), c.depot as u32, c.log_prob, c.value, version)
            })
            .collect();
        decisions += records.len() as u64;
        drop(readers);
        samples.clear();
        tamper.actions(&mut records, &meta);
        if !records.is_empty() {
            ports.send(&records)?;
        }
    }
    Ok(decisions)
}
