//! Who is sending: every registered actor holds a lease, kept by its segments and heartbeats,
//! and numbers its segments 0, 1, 2, ... The registry refuses segments of unknown or lapsed
//! registrations, replays and segments whose shape differs from the registration, and counts
//! the segments a gap in the numbers shows were lost. Leases run on the learner's waking time:
//! a stretch in which the learner itself did not run (stopped, starved of CPU, its host
//! suspended) is not charged to actors, which could not have been heard in it.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use rand::Rng;

/// How long a registration lasts without a segment or heartbeat, unless configured.
pub const DEFAULT_LEASE: Duration = Duration::from_secs(10);

/// How often the learner's clock thread calls [`Registry::tick`].
pub const TICK: Duration = Duration::from_millis(250);

/// A gap this long between the learner's own signs of life (ticks and calls) is a stall of the
/// learner, not an actor's silence: eight ticks missed.
const STALL: Duration = Duration::from_secs(2);

/// Registrations held at most at once (a bound on what `Register` calls can make us keep).
pub const MAX_REGISTRATIONS: usize = 4096;

struct Entry {
    actor_id: String,
    num_envs: u32,
    /// The sequence number the next segment should carry.
    next: u64,
    renewed: Instant,
    /// It has heard that the run is finished.
    told: bool,
}

/// The most segments one gap in a registration's sequence may count as lost: days of an
/// actor's segments. A larger jump is refused, so that one forged number cannot send the
/// lost-segment counter (summed over every actor) past any meaning.
pub const MAX_GAP: u64 = 1 << 20;

pub struct Registry {
    lease: Duration,
    state: Mutex<Leases>,
}

/// What the registry's one lock guards.
#[derive(Default)]
struct Leases {
    entries: HashMap<u64, Entry>,
    /// When the learner last showed it was running; `None` until the clock first ticks.
    awake: Option<Instant>,
}

/// Why a segment or heartbeat was refused.
#[derive(Debug, PartialEq)]
pub enum Refusal {
    /// Unknown, or its lease lapsed: the actor must register again.
    Unregistered(String),
    /// A sequence number already seen.
    Replay(String),
    /// The segment does not match what the actor registered.
    Mismatch(String),
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Refusal::Unregistered(m) | Refusal::Replay(m) | Refusal::Mismatch(m) => f.write_str(m),
        }
    }
}

impl Registry {
    pub fn new(lease: Duration) -> Registry {
        Registry {
            lease,
            state: Mutex::default(),
        }
    }

    pub fn lease(&self) -> Duration {
        self.lease
    }

    fn state(&self) -> std::sync::MutexGuard<'_, Leases> {
        self.state
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The registry at `now`, locked, with lapsed registrations dropped.
    fn purged(&self, now: Instant) -> std::sync::MutexGuard<'_, Leases> {
        let mut state = self.state();
        state.purge(now, self.lease);
        state
    }

    /// Notes that the learner runs (its clock thread calls this every [`TICK`]); the first tick
    /// starts the watch for stalls.
    pub fn tick(&self) {
        self.tick_at(Instant::now());
    }

    fn tick_at(&self, now: Instant) {
        let mut state = self.state();
        state.awake.get_or_insert(now);
        state.forgive_stall(now);
    }

    /// A new registration's id (random, never 0), or `None` when too many are live.
    pub fn register(&self, actor_id: &str, num_envs: u32) -> Option<u64> {
        let now = Instant::now();
        let entries = &mut self.purged(now).entries;
        if entries.len() >= MAX_REGISTRATIONS {
            return None;
        }
        let mut rng = rand::rng();
        let id = loop {
            let id: u64 = rng.random();
            if id != 0 && !entries.contains_key(&id) {
                break id;
            }
        };
        entries.insert(
            id,
            Entry {
                actor_id: actor_id.to_owned(),
                num_envs,
                next: 0,
                renewed: now,
                told: false,
            },
        );
        Some(id)
    }

    /// Renews a registration's lease.
    pub fn renew(&self, id: u64) -> Result<(), Refusal> {
        let now = Instant::now();
        let mut state = self.purged(now);
        state.live(id, self.lease)?.renewed = now;
        Ok(())
    }

    /// Admits segment `sequence` of registration `id` with `num_envs` environments, sent by
    /// `actor_id` where the segment names one (gRPC's do, shared memory's do not), renewing
    /// the lease; returns how many segments before it never arrived.
    pub fn admit(
        &self,
        id: u64,
        sequence: u64,
        num_envs: u32,
        actor_id: Option<&str>,
    ) -> Result<u64, Refusal> {
        let now = Instant::now();
        let mut state = self.purged(now);
        let entry = state.live(id, self.lease)?;
        // The logs name a segment's actor by what it says: it must be the registration's.
        if let Some(claimed) = actor_id.filter(|claimed| *claimed != entry.actor_id) {
            return Err(Refusal::Mismatch(format!(
                "actor_id: registration {id} is actor {}'s, the segment says {claimed}",
                entry.actor_id
            )));
        }
        if num_envs != entry.num_envs {
            return Err(Refusal::Mismatch(format!(
                "num_envs: actor {} registered {} environments, the segment has {num_envs}",
                entry.actor_id, entry.num_envs
            )));
        }
        // An honest actor counts up from 0 and never gets here; a lying one must not wrap the
        // counter back to 0 and so replay everything it sent.
        if sequence == u64::MAX {
            return Err(Refusal::Mismatch(format!(
                "sequence {sequence} of registration {id} is the last there is"
            )));
        }
        if sequence < entry.next {
            return Err(Refusal::Replay(format!(
                "sequence {sequence} of registration {id} was already received (next is {}); a replay",
                entry.next
            )));
        }
        let lost = sequence - entry.next;
        if lost > MAX_GAP {
            return Err(Refusal::Mismatch(format!(
                "sequence {sequence} of registration {id} is {lost} past the next expected ({}); \
                 more than {MAX_GAP} segments lost in one gap is not a gap but a lie",
                entry.next
            )));
        }
        if lost > 0 {
            tracing::warn!(actor = %entry.actor_id, registration = id, lost, "segments lost: a gap in the sequence numbers");
        }
        entry.next = sequence + 1;
        entry.renewed = now;
        Ok(lost)
    }

    /// Registrations whose lease is live.
    pub fn live_count(&self) -> usize {
        self.purged(Instant::now()).entries.len()
    }

    /// Notes that registration `id` has heard that the run is finished.
    pub fn told(&self, id: u64) {
        if let Some(entry) = self.state().entries.get_mut(&id) {
            entry.told = true;
        }
    }

    /// Live registrations that have not heard yet that the run is finished.
    pub fn untold(&self) -> usize {
        let state = self.purged(Instant::now());
        state.entries.values().filter(|e| !e.told).count()
    }

    /// Whether `id` is live now (without renewing it).
    pub fn is_live(&self, id: u64) -> bool {
        self.purged(Instant::now()).live(id, self.lease).is_ok()
    }
}

impl Leases {
    /// Once the clock has ticked: notes the learner awake at `now`, and if it did not run for
    /// longer than [`STALL`] before, extends every lease by that time (less a tick).
    fn forgive_stall(&mut self, now: Instant) {
        let Some(last) = self.awake else { return };
        self.awake = Some(last.max(now));
        let gap = now.saturating_duration_since(last);
        if gap <= STALL {
            return;
        }
        let stalled = gap - TICK;
        for e in self.entries.values_mut() {
            e.renewed = (e.renewed + stalled).min(now);
        }
        tracing::warn!(stalled = ?gap, "the learner did not run for {gap:?} (stopped, starved of CPU or suspended); actors' leases are extended by as much");
    }

    /// Drops the registrations whose `lease` lapsed by `now`, logging each.
    fn purge(&mut self, now: Instant, lease: Duration) {
        self.forgive_stall(now);
        self.entries.retain(|id, e| {
            let live = now.duration_since(e.renewed) < lease;
            if !live {
                tracing::warn!(actor = %e.actor_id, registration = id, ?lease, "actor's lease lapsed; dropped");
            }
            live
        });
    }

    /// Registration `id`, if it is live (the caller purged first).
    fn live(&mut self, id: u64, lease: Duration) -> Result<&mut Entry, Refusal> {
        if id == 0 {
            return Err(Refusal::Unregistered(
                "registration_id is missing; register first".into(),
            ));
        }
        self.entries.get_mut(&id).ok_or_else(|| {
            Refusal::Unregistered(format!(
                "registration {id} is unknown or its lease ({lease:?}) lapsed; register again"
            ))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequences_are_admitted_once_and_gaps_are_counted() {
        let r = Registry::new(DEFAULT_LEASE);
        let id = r.register("a", 2).unwrap();
        assert_ne!(id, 0);
        assert_eq!(r.admit(id, 0, 2, None), Ok(0));
        assert_eq!(r.admit(id, 1, 2, None), Ok(0));
        assert!(matches!(r.admit(id, 1, 2, None), Err(Refusal::Replay(_))));
        assert!(matches!(r.admit(id, 0, 2, None), Err(Refusal::Replay(_))));
        assert_eq!(r.admit(id, 5, 2, None), Ok(3), "2, 3 and 4 lost");
        assert!(
            matches!(r.admit(id, 6, 4, None), Err(Refusal::Mismatch(m)) if m.contains("registered 2"))
        );
        assert!(matches!(
            r.admit(id, 6, 2, Some("b")),
            Err(Refusal::Mismatch(m)) if m.contains("is actor a's, the segment says b")
        ));
        assert_eq!(
            r.admit(id, 6, 2, Some("a")),
            Ok(0),
            "a refusal does not move the sequence"
        );
        // The last sequence number would wrap the next one expected back to 0.
        assert!(
            matches!(r.admit(id, u64::MAX, 2, None), Err(Refusal::Mismatch(m)) if m.contains("the last there is"))
        );
        assert!(matches!(r.admit(id, 0, 2, None), Err(Refusal::Replay(_))));
        assert!(
            matches!(r.admit(id, u64::MAX - 1, 2, None), Err(Refusal::Mismatch(m)) if m.contains("not a gap but a lie"))
        );
        assert_eq!(
            r.admit(id, 7 + MAX_GAP, 2, None),
            Ok(MAX_GAP),
            "the largest gap counts"
        );
        assert!(matches!(r.admit(id, 7, 2, None), Err(Refusal::Replay(_))));
        assert!(matches!(
            r.admit(0, 0, 2, None),
            Err(Refusal::Unregistered(_))
        ));
        assert!(matches!(
            r.admit(id ^ 1, 0, 2, None),
            Err(Refusal::Unregistered(_))
        ));
        assert_eq!(r.live_count(), 1);
        let other = r.register("b", 1).unwrap();
        assert_eq!(r.untold(), 2);
        r.told(id);
        assert_eq!(r.untold(), 1);
        r.told(other);
        assert_eq!(r.untold(), 0);
    }

    #[test]
    fn a_silent_registration_lapses_and_a_renewed_one_does_not() {
        let r = Registry::new(Duration::from_millis(150));
        let (kept, silent) = (
            r.register("kept", 1).unwrap(),
            r.register("silent", 1).unwrap(),
        );
        assert_eq!(r.live_count(), 2);
        for _ in 0..4 {
            std::thread::sleep(Duration::from_millis(50));
            r.renew(kept).unwrap();
        }
        assert_eq!(r.live_count(), 1);
        assert!(r.is_live(kept) && !r.is_live(silent));
        assert!(matches!(r.renew(silent), Err(Refusal::Unregistered(m)) if m.contains("lapsed")));
    }

    /// Live registrations at `now`, purging as the calls do.
    fn live_at(r: &Registry, now: Instant) -> usize {
        r.purged(now).entries.len()
    }

    #[test]
    fn a_stall_of_the_learner_is_not_charged_to_leases_but_an_actors_silence_is() {
        // Before the clock first ticks there is no watch: a 30 s gap is the actor's silence.
        let unwatched = Registry::new(Duration::from_secs(10));
        let start = Instant::now();
        unwatched.register("silent", 1).unwrap();
        assert_eq!(live_at(&unwatched, start + Duration::from_secs(30)), 0);

        let r = Registry::new(Duration::from_secs(10));
        let start = Instant::now();
        let kept = r.register("stopped with the learner", 1).unwrap();
        r.tick_at(start);
        // The learner stopped for 30 s, ticking nothing: the lease is extended by that time.
        let resumed = start + Duration::from_secs(30);
        assert_eq!(live_at(&r, resumed), 1);
        // Awake from then on, ticking, the same actor silent lapses after its 10 s.
        let mut ticked = resumed;
        for (at, live) in [(9, 1), (11, 0)] {
            while ticked < resumed + Duration::from_secs(at) {
                ticked += TICK;
                r.tick_at(ticked);
            }
            assert_eq!(
                live_at(&r, ticked),
                live,
                "{at} s after the learner resumed"
            );
        }
        assert!(matches!(r.renew(kept), Err(Refusal::Unregistered(_))));
    }
}
