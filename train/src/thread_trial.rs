//! `update_threads = 0`: whether one thread or two runs a minibatch step faster, timed on the
//! run's own steps. Which is faster depends on the machine (a second core that shares its
//! physical core under a hypervisor adds little and costs a hand-off per step) and on what
//! else runs during the update (actors beside the learner), so a fixed default is wrong
//! somewhere, and one measurement can fall in a passing phase of a shared host; so the
//! counts are timed on the run's first steps and again every [`PERIOD`] steps for the whole
//! run. The timed steps are not wasted, and the choice changes no float: the objective cuts
//! a minibatch into the same shares whichever count computes them (see
//! [`crate::backprop::Objective`]).

use std::collections::VecDeque;
use std::fmt;
use std::time::Duration;

/// Steps per block. The counts take turns by blocks so that a drift in the machine's speed
/// falls on both alike; the first step of a block is not timed, since it pays for the
/// switch (two threads' helper wakes from sleep, which at one step after another it does not).
pub const BLOCK: usize = 4;
/// Blocks of each count at the start of a run: the first choice waits for them.
pub const FIRST_BLOCKS: usize = 16;
/// Steps of the first trial: two fifths of the first iteration at n = 2048, M = 64, K = 10.
pub const FIRST_STEPS: usize = 2 * FIRST_BLOCKS * BLOCK;
/// After the first trial, every this many steps begin with [`RECHECK_BLOCKS`] blocks of each
/// count (a tenth of the steps), the rest on the count in use.
pub const PERIOD: usize = 160;
pub const RECHECK_BLOCKS: usize = 2;
/// Timed steps kept per count, the latest: as many as the first trial times.
pub const WINDOW: usize = FIRST_BLOCKS * (BLOCK - 1);
/// After the first choice, the other count takes over only when its median step is faster by
/// this factor, so that two counts about as fast do not take turns.
pub const MARGIN: f64 = 0.95;

/// The timing of one thread against the most a step may run on.
#[derive(Debug)]
pub struct ThreadTrial {
    candidates: [usize; 2],
    /// Steps taken so far.
    steps: usize,
    /// The latest timed steps' seconds, per candidate.
    seconds: [VecDeque<f64>; 2],
    /// The candidate in use, once the first trial has chosen.
    chosen: Option<usize>,
}

/// What the timing found: the median step of each candidate and the count in use.
#[derive(Clone, Debug, PartialEq)]
pub struct ThreadChoice {
    /// (threads, median milliseconds of a step), fewer threads first.
    pub medians: [(usize, f64); 2],
    pub threads: usize,
}

impl ThreadTrial {
    /// A trial of one thread against `most` (at least 2).
    pub fn new(most: usize) -> ThreadTrial {
        assert!(most >= 2, "a trial needs two thread counts to compare");
        ThreadTrial {
            candidates: [1, most],
            steps: 0,
            seconds: [(); 2].map(|()| VecDeque::with_capacity(WINDOW + 1)),
            chosen: None,
        }
    }

    /// Where the next step falls: in a timed phase (its position there and the phase's
    /// length), or on the count in use.
    fn phase(&self) -> Option<(usize, usize)> {
        if self.steps < FIRST_STEPS {
            return Some((self.steps, FIRST_STEPS));
        }
        let position = (self.steps - FIRST_STEPS) % PERIOD;
        let timed = 2 * RECHECK_BLOCKS * BLOCK;
        (position < timed).then_some((position, timed))
    }

    /// The threads the next step runs on.
    pub fn next_threads(&self) -> usize {
        match (self.phase(), self.chosen) {
            (Some((position, _)), _) => self.candidates[(position / BLOCK) % 2],
            (None, Some(chosen)) => self.candidates[chosen],
            (None, None) => unreachable!("the first trial chooses before its steps end"),
        }
    }

    /// Records the time of the step [`Self::next_threads`] gave; returns the choice when the
    /// first trial makes it and whenever a later timing changes it.
    pub fn record(&mut self, elapsed: Duration) -> Option<ThreadChoice> {
        let phase = self.phase();
        self.steps += 1;
        let (position, length) = phase?;
        if !position.is_multiple_of(BLOCK) {
            let times = &mut self.seconds[(position / BLOCK) % 2];
            times.push_back(elapsed.as_secs_f64());
            if times.len() > WINDOW {
                times.pop_front();
            }
        }
        if position + 1 < length {
            return None;
        }
        let medians = [0, 1].map(|i| (self.candidates[i], 1e3 * median(&self.seconds[i])));
        let faster = |a: usize, b: usize, margin: f64| medians[a].1 < margin * medians[b].1;
        let chosen = match self.chosen {
            // A tie keeps one thread: the second would only add a hand-off.
            None => usize::from(faster(1, 0, 1.0)),
            Some(current) if faster(1 - current, current, MARGIN) => 1 - current,
            Some(_) => return None,
        };
        self.chosen = Some(chosen);
        Some(ThreadChoice {
            medians,
            threads: self.candidates[chosen],
        })
    }
}

fn median(xs: &VecDeque<f64>) -> f64 {
    let mut xs: Vec<f64> = xs.iter().copied().collect();
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

impl fmt::Display for ThreadChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let [(few, few_ms), (many, many_ms)] = self.medians;
        write!(
            f,
            "update_threads = 0 runs on {} thread{}: a minibatch step took {few_ms:.3} ms on {few}, \
             {many_ms:.3} ms on {many} (medians of the latest {WINDOW} timed steps each)",
            self.threads,
            if self.threads == 1 { "" } else { "s" },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(x: f64) -> Duration {
        Duration::from_secs_f64(x / 1e3)
    }

    /// Runs a trial for `steps` steps, a step on `threads` taking `time(threads, k)` ms, k
    /// counting that count's steps from 0; returns the counts the steps ran on and the
    /// choices made, with the step each came after.
    fn run(
        most: usize,
        steps: usize,
        time: impl Fn(usize, usize) -> f64,
    ) -> (Vec<usize>, Vec<(usize, ThreadChoice)>) {
        let mut trial = ThreadTrial::new(most);
        let (mut order, mut choices) = (Vec::new(), Vec::new());
        for step in 1..=steps {
            let threads = trial.next_threads();
            let k = order.iter().filter(|&&t| t == threads).count();
            order.push(threads);
            if let Some(choice) = trial.record(ms(time(threads, k))) {
                choices.push((step, choice));
            }
        }
        (order, choices)
    }

    /// The first trial's choice.
    fn first(most: usize, time: impl Fn(usize, usize) -> f64) -> ThreadChoice {
        let (_, choices) = run(most, FIRST_STEPS, time);
        assert_eq!(
            choices.len(),
            1,
            "one choice after the first trial: {choices:?}"
        );
        assert_eq!(choices[0].0, FIRST_STEPS);
        choices[0].1.clone()
    }

    #[test]
    fn the_first_trial_takes_turns_by_blocks_and_the_faster_median_wins() {
        // Two threads faster, but the first step of each of their blocks slow (the helper
        // woken), and their first block slow throughout (a cold start).
        let time = |t, k| match (t, k) {
            (2, 0..BLOCK) => 9.0,
            (2, k) if k % BLOCK == 0 => 50.0,
            (2, _) => 0.8,
            _ => 1.2,
        };
        let (order, _) = run(2, FIRST_STEPS, time);
        let blocks: Vec<&[usize]> = order.chunks(BLOCK).collect();
        assert!(
            blocks.iter().all(|b| b.iter().all(|&t| t == b[0])),
            "blocks of one count: {order:?}"
        );
        let firsts: Vec<usize> = blocks.iter().map(|b| b[0]).collect();
        assert_eq!(firsts, [1, 2].repeat(FIRST_BLOCKS), "turns: {order:?}");
        let choice = first(2, time);
        assert_eq!(choice.threads, 2);
        assert_eq!(choice.medians[0].0, 1);
        assert!((choice.medians[0].1 - 1.2).abs() < 1e-9, "{choice:?}");
        assert!((choice.medians[1].1 - 0.8).abs() < 1e-9, "{choice:?}");
        let said = choice.to_string();
        let medians = format!("medians of the latest {WINDOW} timed steps each");
        assert!(
            said.contains("runs on 2 threads")
                && said.contains("0.800 ms on 2")
                && said.contains(&medians),
            "{said}"
        );

        // One thread faster on a machine where the second core adds little.
        let choice = first(2, |t, _| if t == 1 { 1.0 } else { 1.1 });
        assert_eq!(choice.threads, 1);
        assert!(choice.to_string().contains("runs on 1 thread:"), "{choice}");
    }

    #[test]
    fn a_tie_keeps_one_thread_and_more_than_two_are_compared_with_one() {
        assert_eq!(first(2, |_, _| 1.0).threads, 1);
        let (order, _) = run(3, FIRST_STEPS, |t, _| 3.0 / t as f64);
        assert!(order.iter().all(|&t| t == 1 || t == 3), "{order:?}");
        assert_eq!(first(3, |t, _| 3.0 / t as f64).threads, 3);
    }

    #[test]
    fn later_timings_change_the_choice_only_by_more_than_the_margin() {
        let periods = 40;
        let steps = FIRST_STEPS + periods * PERIOD;
        let timed = 2 * RECHECK_BLOCKS * BLOCK;
        // Two threads faster at first; from two thirds of the run on, one thread is.
        let switch = FIRST_STEPS + 2 * periods / 3 * PERIOD;
        let (order, choices) = run(2, steps, |_, _| 1.0);
        assert_eq!(
            choices.len(),
            1,
            "equal times: the first choice stays, {choices:?}"
        );
        // Between timed phases, every step runs on the count in use.
        for (i, &t) in order.iter().enumerate().skip(FIRST_STEPS) {
            if (i - FIRST_STEPS) % PERIOD >= timed {
                assert_eq!(t, 1, "step {i} on the tie's choice");
            }
        }
        let shifting = std::cell::Cell::new(0);
        let (order, choices) = run(2, steps, |t, _| {
            shifting.set(shifting.get() + 1);
            match (t, shifting.get() > switch) {
                (2, false) => 0.5,
                (2, true) => 2.0,
                _ => 1.0,
            }
        });
        let counts: Vec<usize> = choices.iter().map(|(_, c)| c.threads).collect();
        assert_eq!(counts, [2, 1], "{choices:?}");
        let (at, _) = choices[1];
        assert!(
            at > switch && (at - FIRST_STEPS) % PERIOD == timed,
            "changed after a timed phase: {at}"
        );
        assert_eq!(order[at], 1, "the step after the change runs on it");
        // Two threads turning 3 % slower than one is within the margin: the choice stays.
        let (_, choices) = run(2, steps, |t, k| match t {
            2 if k > 2 * WINDOW => 1.03,
            2 => 0.9,
            _ => 1.0,
        });
        assert_eq!(choices.len(), 1, "within the margin: {choices:?}");
    }

    #[test]
    #[should_panic(expected = "two thread counts")]
    fn a_trial_of_one_thread_alone_is_refused() {
        ThreadTrial::new(1);
    }
}
