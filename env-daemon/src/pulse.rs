//! Signs of life of the daemon's threads. The heartbeat comes from the
//! conductor, so a thread that stopped (a write that never returns, a
//! deadlock) would go unnoticed behind it: each thread beats its own pulse
//! as it goes, and the conductor judges them.

use shm_schemas::run::Silence;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// What a daemon thread was doing when it last showed life.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Activity {
    Playing = 0,
    /// Inside a send, waiting for a reader's full buffer.
    Sending = 1,
    WritingCheckpoint = 2,
    WritingState = 3,
    Done = 4,
}

const ACTIVITIES: [Activity; 5] = [
    Activity::Playing,
    Activity::Sending,
    Activity::WritingCheckpoint,
    Activity::WritingState,
    Activity::Done,
];

impl std::fmt::Display for Activity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Activity::Playing => "playing",
            Activity::Sending => "sending to a reader",
            Activity::WritingCheckpoint => "writing a world's checkpoint",
            Activity::WritingState => "writing a world's state",
            Activity::Done => "done",
        })
    }
}

/// One thread's pulse, on a cache line of its own (threads beat often).
#[repr(align(64))]
#[derive(Default)]
struct Pulse(AtomicU64);

/// Each thread's pulse: a count of its beats and its activity, changed on
/// every beat (a load and a store, no clock: threads beat once a world).
#[derive(Default)]
pub struct Pulses {
    pulses: Vec<Pulse>,
}

impl Pulses {
    pub fn new(threads: usize) -> Pulses {
        Pulses {
            pulses: (0..threads).map(|_| Pulse::default()).collect(),
        }
    }

    /// Thread `thread` is alive, doing `what`.
    pub fn beat(&self, thread: usize, what: Activity) {
        debug_assert!(thread < self.pulses.len(), "thread {thread} has no pulse");
        if let Some(p) = self.pulses.get(thread) {
            let beats = p.0.load(Ordering::Relaxed) >> 8;
            p.0.store((beats + 1) << 8 | what as u64, Ordering::Relaxed);
        }
    }

    pub fn threads(&self) -> usize {
        self.pulses.len()
    }

    fn read(&self, thread: usize) -> u64 {
        self.pulses[thread].0.load(Ordering::Relaxed)
    }
}

/// The conductor's judgement of the pulses. A thread is silent from the
/// first look that found its pulse unchanged, not from its last beat, and a
/// look long after the one before (the conductor itself was held: the
/// whole daemon stopped with Ctrl-Z, a frozen container) starts every clock
/// again: a pause of the whole process is nobody's silence.
pub struct PulseWatch {
    /// Each thread's last pulse seen, and its silence.
    seen: Vec<(u64, Silence)>,
}

impl PulseWatch {
    pub fn new(pulses: &Pulses) -> PulseWatch {
        let now = Instant::now();
        PulseWatch {
            seen: (0..pulses.threads())
                .map(|t| (pulses.read(t), Silence::new(now)))
                .collect(),
        }
    }

    /// The thread silent the longest, if one not done has been for `bound`.
    pub fn stuck(
        &mut self,
        pulses: &Pulses,
        bound: Duration,
    ) -> Option<(usize, Activity, Duration)> {
        self.stuck_at(pulses, bound, Instant::now())
    }

    fn stuck_at(
        &mut self,
        pulses: &Pulses,
        bound: Duration,
        now: Instant,
    ) -> Option<(usize, Activity, Duration)> {
        let mut worst = None;
        for (t, (seen, silence)) in self.seen.iter_mut().enumerate() {
            let v = pulses.read(t);
            let quiet = silence.look(now, v != *seen);
            *seen = v;
            let what = ACTIVITIES[((v & 0xff) as usize).min(ACTIVITIES.len() - 1)];
            if what != Activity::Done && quiet >= bound && worst.is_none_or(|(_, _, q)| quiet > q) {
                worst = Some((t, what, quiet));
            }
        }
        worst
    }
}

/// Beats [`Activity::Done`] for its thread however the thread ends (a
/// panic included: it is then reported as a panic, not as stuck).
pub struct DoneOnDrop<'a>(pub &'a Pulses, pub usize);

impl Drop for DoneOnDrop<'_> {
    fn drop(&mut self) {
        self.0.beat(self.1, Activity::Done);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: Duration = Duration::from_secs(5);

    #[test]
    fn a_silent_thread_is_stuck_from_the_first_look_that_found_it_silent() {
        let pulses = Pulses::new(2);
        let t0 = Instant::now();
        let mut watch = PulseWatch::new(&pulses);
        let mut at = t0;
        // Looks every 200 ms; thread 0 beats between them, thread 1 goes
        // quiet after its first beat, writing a checkpoint.
        pulses.beat(1, Activity::WritingCheckpoint);
        for i in 1..=30 {
            at = t0 + Duration::from_millis(200 * i);
            pulses.beat(0, Activity::Playing);
            let found = watch.stuck_at(&pulses, S, at);
            if i < 26 {
                assert_eq!(found, None, "look {i}");
            } else {
                let (t, what, quiet) = found.unwrap();
                assert_eq!((t, what), (1, Activity::WritingCheckpoint));
                assert!(
                    quiet >= S && quiet < S + Duration::from_millis(1100),
                    "{quiet:?}"
                );
            }
        }
        // A thread that is done is never stuck.
        pulses.beat(1, Activity::Done);
        assert_eq!(
            watch.stuck_at(&pulses, S, at + Duration::from_millis(200)),
            None
        );
        assert_eq!(watch.stuck_at(&pulses, S, at + S * 3), None);
    }

    #[test]
    fn a_pause_of_the_whole_daemon_is_nobodys_silence() {
        let pulses = Pulses::new(1);
        let t0 = Instant::now();
        let mut watch = PulseWatch::new(&pulses);
        pulses.beat(0, Activity::Playing);
        assert_eq!(
            watch.stuck_at(&pulses, S, t0 + Duration::from_millis(200)),
            None
        );
        // Stopped for a minute, conductor and thread alike; the first look
        // after it sees the thread's pulse unchanged, and forgives it.
        let back = t0 + Duration::from_secs(60);
        assert_eq!(watch.stuck_at(&pulses, S, back), None);
        pulses.beat(0, Activity::Playing);
        assert_eq!(
            watch.stuck_at(&pulses, S, back + Duration::from_millis(200)),
            None
        );
    }

    #[test]
    fn a_thread_that_panics_is_done_not_stuck() {
        let pulses = Pulses::new(1);
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let _done = DoneOnDrop(&pulses, 0);
            panic!("a bug");
        }));
        assert!(r.is_err());
        let t0 = Instant::now();
        let mut watch = PulseWatch::new(&pulses);
        for i in 1..40 {
            assert_eq!(
                watch.stuck_at(&pulses, S, t0 + Duration::from_millis(200 * i)),
                None
            );
        }
    }
}
