//! The run's episodes: which are in play, and the report of those ended,
//! folded in episode order (the same sums whoever played them) as soon as
//! no earlier episode is still in play. It holds only the episodes that
//! ended before an earlier one: a run of any length takes the same memory.

use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use world::{EpisodeLine, EpisodeStats, ReportBuilder};

#[derive(Default)]
pub struct Episodes {
    /// The next episode a rollout's world takes.
    next: u64,
    in_play: BTreeSet<u64>,
    ended: BTreeMap<u64, EpisodeStats>,
    report: ReportBuilder,
    /// Every ended episode, as it ends (`--episode-log`); the first write
    /// error stops the writing and is kept for the run's end.
    log: Option<std::io::BufWriter<std::fs::File>>,
    log_error: Option<std::io::Error>,
}

impl Episodes {
    /// Rollouts number episodes from `first` on, as worlds take them.
    pub fn new(first: u64) -> Episodes {
        Episodes {
            next: first,
            ..Episodes::default()
        }
    }

    /// Writes each ended episode to `file` as a [`world::EpisodeLine`].
    pub fn log_to(&mut self, file: std::fs::File) {
        self.log = Some(std::io::BufWriter::new(file));
    }

    /// Puts episode `fixed` in play (training's fixed series of a world, or
    /// a resumed one), or a rollout's next one; `None` past `end`. Taken
    /// under the same lock as the folding, a rollout's next episode comes
    /// after every one already folded.
    pub fn start(&mut self, fixed: Option<u64>, end: u64) -> Option<u64> {
        let e = fixed.unwrap_or(self.next);
        if e >= end {
            return None;
        }
        if fixed.is_none() {
            self.next += 1;
        }
        self.in_play.insert(e);
        Some(e)
    }

    /// Episode `e` ended with `stats`; `then` is its world's next episode
    /// when that is fixed (training), put in play at once so that nothing
    /// after it is folded first.
    pub fn end(&mut self, e: u64, stats: EpisodeStats, then: Option<u64>) {
        self.in_play.remove(&e);
        if let Some(t) = then {
            self.in_play.insert(t);
        }
        let stats = self.write_log(e, stats);
        self.ended.insert(e, stats);
        let bound = self.in_play.first().copied().unwrap_or(u64::MAX);
        while let Some(entry) = self.ended.first_entry() {
            if *entry.key() >= bound {
                break;
            }
            self.report.add(&entry.remove());
        }
    }

    /// Episodes ended but not yet folded (held behind an earlier one).
    pub fn held(&self) -> usize {
        self.ended.len()
    }

    /// Writes episode `e` to the log, if there is one; its stats back.
    fn write_log(&mut self, e: u64, stats: EpisodeStats) -> EpisodeStats {
        let Some(log) = &mut self.log else {
            return stats;
        };
        let line = EpisodeLine { episode: e, stats };
        let json = serde_json::to_string(&line).expect("an episode serialises");
        if let Err(err) = writeln!(log, "{json}") {
            self.log = None;
            self.log_error = Some(err);
        }
        line.stats
    }

    /// Flushes the episode log; the first error it met, if any.
    pub fn finish_log(&mut self) -> std::io::Result<()> {
        if let Some(e) = self.log_error.take() {
            return Err(e);
        }
        match self.log.take() {
            Some(mut log) => log.flush(),
            None => Ok(()),
        }
    }

    /// The report of every ended episode, in episode order.
    pub fn into_report(mut self) -> ReportBuilder {
        for s in std::mem::take(&mut self.ended).into_values() {
            self.report.add(&s);
        }
        self.report
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(r: f64) -> EpisodeStats {
        EpisodeStats {
            fleet_reward: r,
            decisions: 1,
            ..Default::default()
        }
    }

    /// Whatever the order episodes end in, the report is the in-order one,
    /// and only the episodes behind an earlier one in play are held.
    #[test]
    fn the_report_folds_in_episode_order_and_holds_only_the_early_ones() {
        let rewards: Vec<f64> = (0..50).map(|i| (i as f64 * 0.37).sin() * 100.0).collect();
        let mut in_order = ReportBuilder::default();
        rewards.iter().for_each(|&r| in_order.add(&stats(r)));
        let want = in_order.finish("p", 1, 1.0);
        // Three worlds; world 0's episodes take five times as long.
        let mut eps = Episodes::new(0);
        let mut worlds: Vec<Option<u64>> = (0..3).map(|_| eps.start(None, 50)).collect();
        let mut clock = [0u32; 3];
        let mut most_held = 0;
        while worlds.iter().any(Option::is_some) {
            for w in 0..3 {
                let Some(e) = worlds[w] else { continue };
                clock[w] += 1;
                if clock[w] >= if w == 0 { 5 } else { 1 } {
                    clock[w] = 0;
                    eps.end(e, stats(rewards[e as usize]), None);
                    worlds[w] = eps.start(None, 50);
                }
            }
            most_held = most_held.max(eps.held());
        }
        assert!(most_held <= 10, "held {most_held}");
        let got = eps.into_report().finish("p", 1, 1.0);
        assert_eq!(got, want);
    }
}
