//! Handing work between the threads of one split computation: a minibatch's shares between
//! the threads of one update step, a planning call's blocks of rows between the caller and
//! the agent's planning helpers. Both halves of each of a step's three phases (the
//! gradient's shares, their sum and norm, the optimiser's update) end close together, and
//! between steps the next minibatch's gathering takes microseconds: a receiver that polls
//! through such gaps skips a sleeping thread's wake-up, tens of microseconds under a
//! hypervisor, three times a step. A longer gap, such as an iteration's collection, costs
//! [`POLL`] of spinning before the thread sleeps.

use std::sync::mpsc;
use std::time::{Duration, Instant};

/// How long a thread of the minibatch step polls for its next message before it sleeps.
pub const POLL: Duration = Duration::from_micros(200);

/// The next message on `rx`, polling for up to [`POLL`] before sleeping on it.
pub fn receive<T>(rx: &mpsc::Receiver<T>) -> Result<T, mpsc::RecvError> {
    receive_polling(rx, POLL)
}

/// The next message on `rx`, polling for up to `poll` before sleeping on it.
pub fn receive_polling<T>(rx: &mpsc::Receiver<T>, poll: Duration) -> Result<T, mpsc::RecvError> {
    let start = Instant::now();
    loop {
        match rx.try_recv() {
            Ok(message) => return Ok(message),
            Err(mpsc::TryRecvError::Disconnected) => return Err(mpsc::RecvError),
            Err(mpsc::TryRecvError::Empty) if start.elapsed() < poll => std::hint::spin_loop(),
            Err(mpsc::TryRecvError::Empty) => return rx.recv(),
        }
    }
}

/// What a hand-off costs, for `ptn bench limits`: `steps` steps shaped as the update's (the
/// main thread sends a share to a helper, both work for `work`, the main thread waits for the
/// helper's answer, then works alone for `gap` before the next), each receiver polling for up
/// to `poll`. Returns each step's time beyond `work`, in microseconds, sorted.
pub fn step_overhead(poll: Duration, work: Duration, gap: Duration, steps: usize) -> Vec<f64> {
    let busy = |d: Duration| {
        let start = Instant::now();
        while start.elapsed() < d {
            std::hint::spin_loop();
        }
    };
    let (jobs, inbox) = mpsc::channel::<()>();
    let (answers, done) = mpsc::channel::<()>();
    let helper = std::thread::spawn(move || {
        while receive_polling(&inbox, poll).is_ok() {
            busy(work);
            if answers.send(()).is_err() {
                break;
            }
        }
    });
    let mut overheads = Vec::with_capacity(steps);
    for _ in 0..steps {
        let start = Instant::now();
        jobs.send(())
            .expect("the helper runs until the sender is dropped");
        busy(work);
        receive_polling(&done, poll).expect("the helper answers every job");
        overheads.push((start.elapsed().saturating_sub(work)).as_secs_f64() * 1e6);
        busy(gap);
    }
    drop(jobs);
    helper.join().expect("the helper does not panic");
    overheads.sort_by(f64::total_cmp);
    overheads
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_message_is_received_whether_it_comes_while_polling_or_after() {
        for delay in [Duration::ZERO, POLL * 3] {
            let (tx, rx) = mpsc::channel();
            let sender = std::thread::spawn(move || {
                std::thread::sleep(delay);
                tx.send(7).unwrap();
            });
            assert_eq!(receive(&rx), Ok(7), "sent after {delay:?}");
            sender.join().unwrap();
            assert_eq!(receive(&rx), Err(mpsc::RecvError), "the sender is gone");
        }
    }

    #[test]
    fn every_step_is_timed_beyond_its_work() {
        let overheads = step_overhead(POLL, Duration::from_micros(50), Duration::ZERO, 20);
        assert_eq!(overheads.len(), 20);
        assert!(overheads.windows(2).all(|w| w[0] <= w[1]), "sorted");
        assert!(overheads.iter().all(|o| o.is_finite() && *o >= 0.0));
    }
}
