//! When an actor collects its next segment. Collecting faster than the learner learns only
//! makes segments that wait in queues until they are too old to use, and on a shared machine
//! the work is taken from the learner's core.
//!
//! * **Synchronous mode**: after each segment the actor waits for the next weights version, up
//!   to the learner's `sync_wait`, then carries on with the old one (a peer has died and the
//!   learner needs more of this version).
//! * **Asynchronous mode**: the actor keeps at most [`LEAD`] segments ahead of the versions it
//!   has seen: every new version earns it `per_version` more segments (one at first: each
//!   actor's segment is its share of an iteration). When no version comes within three times
//!   the usual interval between versions, the actor carries on with one more segment: the
//!   learner may be waiting for segments that are not coming, or only be slow this once (an
//!   evaluation, a checkpoint). When that happens in two versions in a row, a peer has died or
//!   lags, and the actor earns one more segment per version from then on. After
//!   [`CALM_VERSIONS`] versions without such a wait it tries one fewer again, so a peer that
//!   comes back is not met with a surplus for good.

use std::time::{Duration, Instant};

/// Segments an asynchronous actor may be ahead of the newest version it has seen: one for the
/// learner to learn from, one ready for its next iteration.
pub const LEAD: u32 = 2;

/// Versions without a timed-out wait before an asynchronous actor tries one segment fewer
/// per version.
pub const CALM_VERSIONS: u32 = 16;

/// Segments per version an asynchronous actor never goes beyond.
const MAX_PER_VERSION: u32 = 8;

/// The wait for a version before anything is known of their pace.
const FIRST_WAIT: Duration = Duration::from_secs(1);

#[derive(Debug)]
pub enum Pacer {
    Sync {
        wait: Duration,
        /// A segment of the current version has been sent.
        owed: bool,
    },
    Async(Credit),
}

#[derive(Debug)]
pub struct Credit {
    /// Segments that may be collected before a newer version.
    credit: u32,
    per_version: u32,
    /// Versions in a row without a timed-out wait.
    calm: u32,
    /// Versions in a row with one, counting the current one if it has had one.
    short: u32,
    /// The current version has had a timed-out wait.
    waited_in_vain: bool,
    last: Option<(u64, Instant)>,
    /// Smoothed interval between versions.
    interval: Option<Duration>,
}

impl Pacer {
    /// A pacer for the learner's mode: `sync_wait` is zero in asynchronous mode.
    pub fn new(sync_wait: Duration) -> Pacer {
        if sync_wait.is_zero() {
            Pacer::Async(Credit {
                credit: LEAD,
                per_version: 1,
                calm: 0,
                short: 0,
                waited_in_vain: false,
                last: None,
                interval: None,
            })
        } else {
            Pacer::Sync {
                wait: sync_wait,
                owed: false,
            }
        }
    }

    /// The actor acts with weights `version` from `now` on.
    pub fn adopted(&mut self, version: u64, now: Instant) {
        match self {
            Pacer::Sync { owed, .. } => *owed = false,
            Pacer::Async(c) => c.adopted(version, now),
        }
    }

    /// A segment has been sent.
    pub fn sent(&mut self) {
        match self {
            Pacer::Sync { owed, .. } => *owed = true,
            Pacer::Async(c) => c.credit = c.credit.saturating_sub(1),
        }
    }

    /// How long to wait for newer weights before collecting the next segment (zero: collect
    /// at once).
    pub fn wait(&self) -> Duration {
        match self {
            Pacer::Sync { wait, owed } => {
                if *owed {
                    *wait
                } else {
                    Duration::ZERO
                }
            }
            Pacer::Async(c) if c.credit > 0 => Duration::ZERO,
            Pacer::Async(c) => c
                .interval
                .map_or(FIRST_WAIT, |i| (3 * i).max(Duration::from_millis(20))),
        }
    }

    /// The wait ended without newer weights: the next segment is collected with the old ones.
    pub fn timed_out(&mut self) {
        match self {
            Pacer::Sync { owed, .. } => *owed = false,
            Pacer::Async(c) => c.timed_out(),
        }
    }

    /// Segments earned per version (1 in synchronous mode).
    pub fn per_version(&self) -> u32 {
        match self {
            Pacer::Sync { .. } => 1,
            Pacer::Async(c) => c.per_version,
        }
    }
}

impl Credit {
    fn timed_out(&mut self) {
        self.credit += 1;
        self.calm = 0;
        if !self.waited_in_vain {
            self.waited_in_vain = true;
            self.short += 1;
            if self.short >= 2 {
                self.per_version = (self.per_version + 1).min(MAX_PER_VERSION);
                self.short = 0;
            }
        }
    }

    fn adopted(&mut self, version: u64, now: Instant) {
        let Some((last, at)) = self.last else {
            self.last = Some((version, now));
            return;
        };
        if version <= last {
            return;
        }
        let gap = now.saturating_duration_since(at);
        self.interval = Some(match self.interval {
            Some(i) => i.mul_f64(0.75) + gap.mul_f64(0.25),
            None => gap,
        });
        let versions = (version - last).min(u64::from(LEAD)) as u32;
        self.credit = (self.credit + versions * self.per_version).min(LEAD.max(self.per_version));
        if !self.waited_in_vain {
            self.short = 0;
            self.calm += 1;
        }
        self.waited_in_vain = false;
        if self.calm >= CALM_VERSIONS && self.per_version > 1 {
            self.per_version -= 1;
            self.calm = 0;
        }
        self.last = Some((version, now));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ASYNC: Duration = Duration::ZERO;

    /// Collects while the pacer lets it (at most `max` segments), returning how many.
    fn collect(p: &mut Pacer, max: u32) -> u32 {
        let mut n = 0;
        while n < max && p.wait().is_zero() {
            p.sent();
            n += 1;
        }
        n
    }

    #[test]
    fn sync_mode_sends_one_segment_per_version_and_carries_on_after_the_wait() {
        let mut p = Pacer::new(Duration::from_secs(30));
        let t = Instant::now();
        p.adopted(0, t);
        assert_eq!(collect(&mut p, 10), 1);
        assert_eq!(p.wait(), Duration::from_secs(30));
        p.adopted(1, t);
        assert_eq!(collect(&mut p, 10), 1);
        p.timed_out();
        assert_eq!(collect(&mut p, 10), 1, "the old version once more");
    }

    #[test]
    fn an_async_actor_keeps_two_segments_ahead_then_one_per_version() {
        let mut p = Pacer::new(ASYNC);
        let mut t = Instant::now();
        p.adopted(0, t);
        assert_eq!(collect(&mut p, 10), LEAD);
        assert_eq!(p.wait(), FIRST_WAIT, "nothing known of the pace yet");
        for v in 1..50 {
            t += Duration::from_millis(100);
            p.adopted(v, t);
            assert_eq!(collect(&mut p, 10), 1, "version {v}");
        }
        assert_eq!(
            p.wait(),
            Duration::from_millis(300),
            "three times the interval"
        );
        // A learner that skipped versions (other actors supplied them) earns no burst.
        t += Duration::from_millis(100);
        p.adopted(60, t);
        assert_eq!(collect(&mut p, 10), LEAD);
    }

    /// Adopts `versions` more versions 100 ms apart, collecting what the pacer allows after each.
    fn versions(p: &mut Pacer, from: u64, to: u64, t: &mut Instant) -> Vec<u32> {
        (from..to)
            .map(|v| {
                *t += Duration::from_millis(100);
                p.adopted(v, *t);
                collect(p, 10)
            })
            .collect()
    }

    #[test]
    fn one_slow_iteration_earns_one_segment_and_no_more() {
        let mut p = Pacer::new(ASYNC);
        let mut t = Instant::now();
        p.adopted(0, t);
        collect(&mut p, 10);
        versions(&mut p, 1, 5, &mut t);
        p.timed_out();
        assert_eq!(collect(&mut p, 10), 1);
        assert_eq!(versions(&mut p, 5, 10, &mut t), [1; 5]);
        assert_eq!(p.per_version(), 1);
    }

    #[test]
    fn a_missing_peer_raises_the_segments_per_version_and_calm_lowers_them_again() {
        let mut p = Pacer::new(ASYNC);
        let mut t = Instant::now();
        p.adopted(0, t);
        collect(&mut p, 10);
        versions(&mut p, 1, 5, &mut t);
        // The learner needs a second segment per version from this actor: waits time out in
        // two versions in a row.
        p.timed_out();
        assert_eq!(collect(&mut p, 10), 1);
        assert_eq!(versions(&mut p, 5, 6, &mut t), [1]);
        p.timed_out();
        assert_eq!(p.per_version(), 2);
        assert_eq!(collect(&mut p, 10), 1);
        // Version 6 came after the wait that timed out; the calm ones follow it.
        let calm = versions(&mut p, 6, 7 + CALM_VERSIONS as u64, &mut t);
        assert_eq!(calm, [2; 1 + CALM_VERSIONS as usize], "two per version now");
        assert_eq!(p.per_version(), 1, "calm for {CALM_VERSIONS} versions");
        for v in 0..40 {
            p.timed_out();
            versions(&mut p, 100 + v, 101 + v, &mut t);
        }
        assert_eq!(p.per_version(), MAX_PER_VERSION);
    }
}
