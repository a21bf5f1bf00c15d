//! When an actor collects its next segment. Collecting faster than the learner learns only
//! makes segments that wait in queues until they are too old to use, and on a shared machine
//! the work is taken from the learner's core.
//!
//! * **Synchronous mode**: after each segment the actor waits for the next weights version, up
//!   to the learner's `sync_wait`, then carries on with the old one (a peer has died and the
//!   learner needs more of this version).
//! * **Asynchronous mode**: every new version earns the actor `per_version` more segments (one
//!   at first: each actor's segment is its share of an iteration), and it stays at most
//!   [`LEAD`] versions' worth ahead: one share for the learner to learn from, one ready for its
//!   next iteration. When no version comes within three times the usual interval between
//!   versions, the actor carries on with one more segment: the learner may be waiting for
//!   segments that are not coming, or only be slow this once (an evaluation). When that
//!   happens in two versions in a row, a peer has died or lags, and the actor supplies from
//!   then on what the last of them took. After [`CALM_VERSIONS`] versions without such a
//!   wait it tries one segment fewer per version, so that a peer that comes back is not met
//!   with a surplus for good; each time such a try fails, the next one waits twice as long.

use std::time::{Duration, Instant};

/// Versions' worth of segments an asynchronous actor may be ahead of the newest version it
/// has seen.
const LEAD: u32 = 2;

/// Versions without a timed-out wait before an asynchronous actor first tries one segment
/// fewer per version.
const CALM_VERSIONS: u32 = 16;

/// The longest it waits between such tries.
const MAX_CALM_VERSIONS: u32 = 256;

/// The wait for a version before anything is known of their pace.
const FIRST_WAIT: Duration = Duration::from_secs(1);

#[derive(Debug)]
pub(crate) enum Pacer {
    Sync {
        wait: Duration,
        /// A segment of the current version has been sent.
        owed: bool,
    },
    Async(Credit),
}

#[derive(Debug)]
pub(crate) struct Credit {
    /// Segments that may be collected before a newer version.
    credit: u32,
    per_version: u32,
    /// Segments sent since the current version came.
    sent: u32,
    /// The current version has had a timed-out wait.
    waited_in_vain: bool,
    /// Versions in a row that had one.
    short: u32,
    /// Versions in a row that had none.
    calm: u32,
    /// Calm versions before the next try of one segment fewer.
    calm_needed: u32,
    /// `per_version` was lowered and has not yet held for `calm_needed` versions.
    trying_fewer: bool,
    last: Option<(u64, Instant)>,
    /// Smoothed interval between versions that came without a timed-out wait (those
    /// include the actor's own wait, and would stretch the next one).
    interval: Option<Duration>,
}

impl Pacer {
    /// A pacer for the learner's mode: `sync_wait` is zero in asynchronous mode.
    pub fn new(sync_wait: Duration) -> Pacer {
        if sync_wait.is_zero() {
            Pacer::Async(Credit {
                credit: LEAD,
                per_version: 1,
                sent: 0,
                waited_in_vain: false,
                short: 0,
                calm: 0,
                calm_needed: CALM_VERSIONS,
                trying_fewer: false,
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
            Pacer::Async(c) => {
                c.credit = c.credit.saturating_sub(1);
                c.sent += 1;
            }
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
            Pacer::Async(c) => {
                c.credit += 1;
                c.waited_in_vain = true;
            }
        }
    }
}

impl Credit {
    fn adopted(&mut self, version: u64, now: Instant) {
        let Some((last, at)) = self.last else {
            self.last = Some((version, now));
            return;
        };
        if version <= last {
            return;
        }
        if self.waited_in_vain {
            self.calm = 0;
            self.short += 1;
            if self.short >= 2 {
                self.per_version = (self.per_version + 1).max(self.sent);
                self.short = 0;
                if self.trying_fewer {
                    self.trying_fewer = false;
                    self.calm_needed = (2 * self.calm_needed).min(MAX_CALM_VERSIONS);
                }
            }
        } else {
            let gap = now.saturating_duration_since(at);
            self.interval = Some(match self.interval {
                Some(i) => i.mul_f64(0.75) + gap.mul_f64(0.25),
                None => gap,
            });
            self.short = 0;
            self.calm += 1;
            if self.calm >= self.calm_needed {
                self.calm = 0;
                if self.trying_fewer {
                    // The try held: the next one comes as soon as the first did.
                    self.trying_fewer = false;
                    self.calm_needed = CALM_VERSIONS;
                } else if self.per_version > 1 {
                    self.per_version -= 1;
                    self.trying_fewer = true;
                }
            }
        }
        let versions = (version - last).min(u64::from(LEAD)) as u32;
        self.credit = (self.credit + versions * self.per_version).min(LEAD * self.per_version);
        self.sent = 0;
        self.waited_in_vain = false;
        self.last = Some((version, now));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ASYNC: Duration = Duration::ZERO;

    fn per_version(p: &Pacer) -> u32 {
        match p {
            Pacer::Sync { .. } => 1,
            Pacer::Async(c) => c.per_version,
        }
    }

    /// Collects while the pacer lets it (at most `max` segments), returning how many.
    fn collect(p: &mut Pacer, max: u32) -> u32 {
        let mut n = 0;
        while n < max && p.wait().is_zero() {
            p.sent();
            n += 1;
        }
        n
    }

    /// Versions `from..to`, 100 ms apart, with what the pacer lets be collected after each.
    fn versions(p: &mut Pacer, from: u64, to: u64, t: &mut Instant) -> Vec<u32> {
        (from..to)
            .map(|v| {
                *t += Duration::from_millis(100);
                p.adopted(v, *t);
                collect(p, 100)
            })
            .collect()
    }

    /// A version for which the learner needed `needed` segments from this actor: what the
    /// pacer allows, then timed-out waits until `needed` have been sent.
    fn short_version(p: &mut Pacer, v: u64, needed: u32, t: &mut Instant) {
        *t += Duration::from_millis(100);
        p.adopted(v, *t);
        let mut sent = collect(p, needed);
        while sent < needed {
            assert!(!p.wait().is_zero());
            *t += p.wait();
            p.timed_out();
            sent += collect(p, needed - sent);
        }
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
        assert_eq!(versions(&mut p, 1, 50, &mut t), [1; 49]);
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
        assert_eq!(per_version(&p), 1);
        assert_eq!(
            p.wait(),
            Duration::from_millis(300),
            "the slow gap is not the pace"
        );
    }

    #[test]
    fn an_actor_left_alone_supplies_the_whole_iteration_after_two_versions() {
        let mut p = Pacer::new(ASYNC);
        let mut t = Instant::now();
        p.adopted(0, t);
        collect(&mut p, 10);
        versions(&mut p, 1, 5, &mut t);
        // Nine shares per version are wanted of it now (its peers are gone).
        short_version(&mut p, 5, 9, &mut t);
        short_version(&mut p, 6, 9, &mut t);
        assert_eq!(p.wait(), Duration::from_millis(300), "waits never stretch");
        assert_eq!(versions(&mut p, 7, 9, &mut t), [9, 9]);
        assert_eq!(per_version(&p), 9);
    }

    #[test]
    fn fewer_segments_are_tried_after_calm_versions_and_less_often_when_the_try_fails() {
        let mut p = Pacer::new(ASYNC);
        let mut t = Instant::now();
        p.adopted(0, t);
        collect(&mut p, 10);
        short_version(&mut p, 1, 2, &mut t);
        short_version(&mut p, 2, 2, &mut t);
        assert_eq!(versions(&mut p, 3, 4, &mut t), [2], "two per version now");
        let calm = versions(&mut p, 4, 4 + CALM_VERSIONS as u64, &mut t);
        assert_eq!(
            calm[..CALM_VERSIONS as usize - 1],
            [2; CALM_VERSIONS as usize - 1]
        );
        assert_eq!(
            per_version(&p),
            1,
            "one fewer after {CALM_VERSIONS} calm versions"
        );
        // The peer is still missing: the try fails, and the next comes after twice as long.
        let mut v = 4 + CALM_VERSIONS as u64;
        for _ in 0..2 {
            short_version(&mut p, v, 2, &mut t);
            v += 1;
        }
        versions(&mut p, v, v + 2 * CALM_VERSIONS as u64, &mut t);
        v += 2 * CALM_VERSIONS as u64;
        assert_eq!(
            per_version(&p),
            2,
            "still two after {} calm versions",
            2 * CALM_VERSIONS - 1
        );
        versions(&mut p, v, v + 1, &mut t);
        assert_eq!(
            per_version(&p),
            1,
            "tried after {} calm versions",
            2 * CALM_VERSIONS
        );
    }
}
