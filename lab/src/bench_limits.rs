//! Figures beside the limits this machine sets: the GEMM rate at the networks' layer shapes
//! (our kernel and libtorch's, one thread, and how much of it several threads keep at once),
//! raw `mj_step`/s, and the loopback gRPC round trip; from them, the fastest the evaluator's
//! `Act` could answer, the learner's gradient step and one process's training SPS could run
//! (PTN d = 2's and PPO's), each set beside what the system measures, as a ratio. (Segment
//! transfer is set beside its limit, a plain memory hand-off of the same bytes, by
//! `ptn bench distributed`.)

use ptn_process::out;
use std::path::PathBuf;
use std::sync::Barrier;
use std::time::{Duration, Instant};

use anyhow::{Result, ensure};
use clap::Parser;
use ptn_model::Algo;
use ptn_model::handoff;
use ptn_model::kernels::{Panels, gemm_accumulate, tanh_in_place};
use ptn_plan::agent::Agent;
use ptn_tasks::{Assets, Env};
use tch::{Device, Kind, Tensor};

use crate::bench_evaluator::{self, TREE};
use crate::bench_learner;
use crate::bench_tasks;

#[derive(Parser)]
pub struct Args {
    /// PTN or PPN weights to serve for the `Act` figures (their task is the one simulated).
    #[arg(long, default_value = "results/Hopper-v4-ptn-d2-s0-1M")]
    weights: PathBuf,
    /// `Act` calls per measurement.
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(10..))]
    calls: u64,
}

/// FLOPs of `rows` rows through a `k → n` layer.
fn dense(rows: f64, k: usize, n: usize) -> f64 {
    2.0 * rows * (k * n) as f64
}

/// FLOPs of one observation's tree (as `ptn_model::implicit` computes it: the parts of the
/// `[ŝ | â]` layers that only see ŝ once per parent).
fn tree_flops(obs: usize, act: usize, hidden: usize, latent: usize, depth: u32, b: usize) -> f64 {
    let (h, l) = (hidden, latent);
    let mut flops = dense(1.0, obs, h) + dense(1.0, h, l);
    let mut nodes = 1.0;
    for _ in 0..depth {
        let children = nodes * b as f64;
        flops += dense(nodes, l, h) + dense(nodes, h, act) // π's mean
            + dense(nodes, l, h) + dense(children, act, h) + dense(children, h, 1) // r̂
            + dense(nodes, l, l) + dense(children, act, l) + dense(children, l + act, l) // f_tr
            + dense(children, l, h) + dense(children, h, 1); // v̂
        nodes = children;
    }
    flops
}

/// FLOPs of one minibatch row's gradient step for PTN at training depth `depth`, as
/// `ptn_train::backprop` computes it: the forward pass (the encoder; d − 1 transitions along
/// the actions taken, two `[ŝ | a] → ŝ` layers each; the policy and reward heads on ŝ⁰ … ŝ^{d−1},
/// the reward reading `[ŝ | a]`; the value head on the same d states) and a backward pass of
/// twice its products (the inputs' and the weights' gradients), the usual 3× the forward, less
/// the observation's gradient (nothing learns from it).
fn train_flops(obs: usize, act: usize, hidden: usize, latent: usize, depth: u32) -> f64 {
    let (h, l, d) = (hidden, latent, depth as f64);
    let encoder = dense(1.0, obs, h) + dense(1.0, h, l);
    let transitions = (d - 1.0) * 2.0 * dense(1.0, l + act, l);
    let policy = d * (dense(1.0, l, h) + dense(1.0, h, act));
    let reward = d * (dense(1.0, l + act, h) + dense(1.0, h, 1));
    let value = d * (dense(1.0, l, h) + dense(1.0, h, 1));
    3.0 * (encoder + transitions + policy + reward + value) - dense(1.0, obs, h)
}

/// FLOPs of one minibatch row's gradient step through one of PPO's networks (`obs → h → h → h
/// → out`: the actor, whose `out` is the action's mean, or the critic, whose `out` is 1), as
/// `ptn_train::backprop` computes it: the forward pass, each layer's weight gradient, and each
/// layer's input gradient but the observation's.
fn ppo_net_flops(obs: usize, hidden: usize, out: usize) -> f64 {
    let h = hidden;
    let forward = dense(1.0, obs, h) + 2.0 * dense(1.0, h, h) + dense(1.0, h, out);
    3.0 * forward - dense(1.0, obs, h)
}

/// GFLOP/s of `c += a·b` at `m × k × n` by `f`, over about 0.2 s.
fn rate(m: usize, k: usize, n: usize, mut f: impl FnMut()) -> f64 {
    f();
    let flops = dense(m as f64, k, n);
    let reps = ((2e8 / flops) as usize).max(3);
    let started = Instant::now();
    for _ in 0..reps {
        f();
    }
    flops * reps as f64 / started.elapsed().as_secs_f64() / 1e9
}

/// Rounds of which a GEMM rate is the best: these machines' speed drifts within seconds.
const GEMM_ROUNDS: usize = 9;

/// The best rates of two ways to compute one `m × k × n` product over [`GEMM_ROUNDS`]
/// rounds, taking turns: a drift then slows both alike instead of deciding their ratio.
fn best_rates_taking_turns(
    m: usize,
    k: usize,
    n: usize,
    mut first: impl FnMut(),
    mut second: impl FnMut(),
) -> (f64, f64) {
    (0..GEMM_ROUNDS).fold((0f64, 0f64), |(a, b), _| {
        (
            a.max(rate(m, k, n, &mut first)),
            b.max(rate(m, k, n, &mut second)),
        )
    })
}

/// Nanoseconds a value of `tanh` in place over `len` values spread over [−4, 4], ours and
/// libtorch's, the best of three rounds of about 0.1 s each: every hidden layer's output
/// goes through one, so beside a layer's GEMM it is the planner's and the learner's other cost.
fn tanh_cost(len: usize) -> (f64, f64) {
    let values: Vec<f32> = (0..len).map(|i| (i % 801) as f32 / 100.0 - 4.0).collect();
    let reps = (1e8 / len as f64).max(3.0) as usize;
    let best = |f: &mut dyn FnMut()| {
        (0..3)
            .map(|_| {
                let started = Instant::now();
                for _ in 0..reps {
                    f();
                }
                started.elapsed().as_secs_f64() * 1e9 / (reps * len) as f64
            })
            .fold(f64::INFINITY, f64::min)
    };
    let mut xs = values.clone();
    // Each round restarts from the same values, so both sides see the same inputs.
    let ours = best(&mut || {
        xs.copy_from_slice(&values);
        tanh_in_place(&mut xs);
    });
    let source = Tensor::from_slice(&values);
    let mut t = source.copy();
    let libtorch = best(&mut || {
        t.copy_(&source);
        let _ = t.tanh_();
    });
    (ours, libtorch)
}

/// How much of `threads` times one thread's GEMM rate our kernel keeps when `threads` threads
/// multiply at once (at the planner's widest shape, `m × k × n`): cores of a virtual machine
/// may share a physical core's arithmetic units, and every core shares the caches and memory,
/// so the limit of several cores is one core's times this, not times the cores. Over
/// [`GEMM_ROUNDS`] rounds each way, taking turns (a host's speed drifts): the best rates'
/// ratio, the limit, and the median of the rounds' ratios, which a host that often runs its
/// cores on one physical core's units keeps well below the best; both at most 1.
fn scaling(threads: usize, m: usize, k: usize, n: usize) -> Scaling {
    if threads == 1 {
        return Scaling {
            best: 1.0,
            median: 1.0,
        };
    }
    let rounds: Vec<(f64, f64)> = (0..GEMM_ROUNDS)
        .map(|_| (rate_each(1, m, k, n), rate_each(threads, m, k, n)))
        .collect();
    let best = |pick: fn(&(f64, f64)) -> f64| rounds.iter().map(pick).fold(0f64, f64::max);
    let ratios = rounds.iter().map(|(alone, together)| together / alone);
    Scaling {
        best: (best(|r| r.1) / best(|r| r.0)).min(1.0),
        median: bench_learner::median(ratios.collect()).min(1.0),
    }
}

/// What several threads multiplying at once keep of one thread's rate each (see [`scaling`]).
#[derive(Clone, Copy)]
struct Scaling {
    best: f64,
    median: f64,
}

/// GFLOP/s of our kernel at `m × k × n` per thread, with `threads` threads multiplying at once.
fn rate_each(threads: usize, m: usize, k: usize, n: usize) -> f64 {
    let start = Barrier::new(threads);
    let total: f64 = std::thread::scope(|scope| {
        let running: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(|| {
                    let (a, b) = (
                        vec![0.5f32; m * k],
                        Panels::pack(&vec![0.25f32; k * n], k, n),
                    );
                    let mut c = vec![0.0f32; m * n];
                    start.wait();
                    rate(m, k, n, || gemm_accumulate(&a, b.all(), &mut c))
                })
            })
            .collect();
        running
            .into_iter()
            .map(|thread| thread.join().expect("a GEMM thread panicked"))
            .sum()
    });
    total / threads as f64
}

pub fn run(args: Args) -> Result<()> {
    let agent = Agent::load(&args.weights)?;
    ensure!(
        agent.can_plan(),
        "{}: a {} model has no tree policy to measure; give PTN or PPN weights",
        args.weights.display(),
        agent.cfg.algo
    );
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let (obs, act) = (agent.obs_dim(), agent.act_dim());
    let (hidden, latent) = (agent.cfg.hidden_dim, agent.cfg.latent_dim);

    out!(
        "GEMM c += a·b at the layer shapes, one thread, GFLOP/s (the best of {GEMM_ROUNDS} rounds, taking turns)"
    )?;
    out!(
        "{:<20} {:>12} {:>12} {:>10}",
        "m × k × n",
        "ours",
        "libtorch",
        "ours/lt"
    )?;
    tch::set_num_threads(1);
    let mut peak: f64 = 0.0;
    // The hidden layers at every batch the planner multiplies, then the heads narrower than
    // a vector (a value, an action) at batch 64's 1 600 leaves, which count in no limit.
    let layers = [1usize, 5, 25, 64, 1600].map(|m| (m, latent, hidden));
    for (m, k, n) in layers
        .into_iter()
        .chain([(1600, hidden, 1), (1600, hidden, act)])
    {
        let (a, b) = (
            vec![0.5f32; m * k],
            Panels::pack(&vec![0.25f32; k * n], k, n),
        );
        let mut c = vec![0.0f32; m * n];
        let (ta, tb) = (
            Tensor::ones([m as i64, k as i64], (Kind::Float, Device::Cpu)),
            Tensor::ones([k as i64, n as i64], (Kind::Float, Device::Cpu)),
        );
        let mut tc = Tensor::zeros([m as i64, n as i64], (Kind::Float, Device::Cpu));
        let (ours, libtorch) = best_rates_taking_turns(
            m,
            k,
            n,
            || gemm_accumulate(&a, b.all(), &mut c),
            || {
                let _ = tc.addmm_(&ta, &tb);
            },
        );
        if n == hidden {
            peak = peak.max(ours).max(libtorch);
        }
        out!(
            "{:<20} {:>12.1} {:>12.1} {:>9.2}×",
            format!("{m} × {k} × {n}"),
            ours,
            libtorch,
            ours / libtorch
        )?;
    }
    let big = 1024;
    let (ta, tb) = (
        Tensor::ones([big, big], (Kind::Float, Device::Cpu)),
        Tensor::ones([big, big], (Kind::Float, Device::Cpu)),
    );
    let mut tc = Tensor::zeros([big, big], (Kind::Float, Device::Cpu));
    let square = (0..GEMM_ROUNDS).fold(0f64, |best, _| {
        best.max(rate(big as usize, big as usize, big as usize, || {
            let _ = tc.addmm_(&ta, &tb);
        }))
    });
    peak = peak.max(square);
    out!(
        "libtorch at 1024 × 1024 × 1024: {square:.1} GFLOP/s; the limit used below: {peak:.1} GFLOP/s a core"
    )?;
    let (ours, libtorch) = tanh_cost(1600 * hidden);
    out!(
        "tanh over {} values, one thread: ours {ours:.2} ns a value, libtorch's {libtorch:.2} \
         (one GEMM row of {latent} × {hidden} at the limit: {:.2} ns a value)",
        1600 * hidden,
        dense(1.0, latent, hidden) / peak / hidden as f64
    )?;
    let mut thread_counts = vec![1, cores.min(2)];
    thread_counts.dedup();
    // The widest layer the planner multiplies at batch 64: 64 × 25 leaves.
    let widest = 1600;
    let scale = |threads: usize| scaling(threads, widest, latent, hidden);
    let all_cores = scale(cores);
    let learner_threads = *thread_counts.last().unwrap();
    out!(
        "our kernel at {widest} × {latent} × {hidden} on {cores} threads at once: {:.2}× one \
         thread's rate each at best, {:.2}× in the median of {GEMM_ROUNDS} rounds taking turns \
         (limits on several threads below count one core's times the best)",
        all_cores.best,
        all_cores.median
    )?;

    let task = agent.cfg.env;
    let assets = Assets::locate()?;
    let mut env = Env::open(task, &assets, 0)?;
    let schedule = bench_tasks::record(&mut env, 20_000)?;
    let seconds = (0..3)
        .map(|_| bench_tasks::time_raw(&assets, task, &schedule))
        .collect::<Result<Vec<f64>>>()?
        .into_iter()
        .fold(f64::INFINITY, f64::min);
    let mj_steps = 20_000.0 * task.frame_skip() as f64 / seconds;
    let env_limit = mj_steps / task.frame_skip() as f64;
    out!(
        "physics, {task}: {mj_steps:.0} raw mj_step/s on one thread = {env_limit:.0} env steps/s \
         (frame skip {}), {:.0} on {cores} cores",
        task.frame_skip(),
        env_limit * cores as f64
    )?;

    let measured = bench_evaluator::measure(&args.weights, args.calls as usize)?;
    let rtt = measured.round_trip.0;
    out!(
        "loopback gRPC, a Status round trip: p50 {rtt:.3} ms, p99 {:.3} ms",
        measured.round_trip.1
    )?;

    let tree = tree_flops(obs, act, hidden, latent, 2, 5);
    let mean = dense(1.0, obs, hidden)
        + dense(1.0, hidden, latent)
        + dense(1.0, latent, hidden)
        + dense(1.0, hidden, act);
    let ms = |flops: f64| flops / (peak * 1e9) * 1e3;
    out!(
        "figures beside their limits ({task}, tree d = 2 b = 5: {:.2} MFLOP an observation, \
         mean: {:.3} MFLOP)",
        tree / 1e6,
        mean / 1e6
    )?;
    out!(
        "{:<44} {:>12} {:>12} {:>10}",
        "figure",
        "measured",
        "limit",
        "ratio"
    )?;
    let line = |name: &str, measured: f64, limit: f64, unit: &str| {
        out!(
            "{:<44} {:>9.3} {unit} {:>9.3} {unit} {:>9.2}×",
            name,
            measured,
            limit,
            measured / limit
        )
    };
    for (policy, flops) in [(TREE, tree), ("mean", mean)] {
        let row = measured.row(policy, 1);
        line(
            &format!("Act {policy}, batch 1, engine p50"),
            row.engine_p50,
            ms(flops),
            "ms",
        )?;
        line(
            &format!("Act {policy}, batch 1, gRPC p50"),
            row.p50,
            rtt + ms(flops),
            "ms",
        )?;
    }
    let row = measured.row(TREE, 64);
    let obs_per_second = row.calls_per_second * 64.0;
    let limit = cores as f64 * all_cores.best * peak * 1e9 / tree;
    out!(
        "{:<44} {:>9.0} /s {:>9.0} /s {:>9.2}×",
        format!("Act {TREE}, batch 64, obs/s ({cores} cores)"),
        obs_per_second,
        limit,
        obs_per_second / limit
    )?;

    if learner_threads > 1 {
        let (work, gap) = (Duration::from_micros(300), Duration::from_micros(40));
        let [sleeping, polling] = [Duration::ZERO, handoff::POLL].map(|poll| {
            let overheads = handoff::step_overhead(poll, work, gap, 2000);
            let mean = overheads.iter().sum::<f64>() / overheads.len() as f64;
            (overheads[overheads.len() / 2], mean)
        });
        out!(
            "the update's hand-off to its second thread (steps of {work:?} on both, {gap:?} \
             apart), time a step beyond its work: sleeping p50 {:.1} µs, mean {:.1}; polling \
             (up to {:?}, as the update does) p50 {:.1} µs, mean {:.1}",
            sleeping.0,
            sleeping.1,
            handoff::POLL,
            polling.0,
            polling.1
        )?;
    }

    // The learner: PTN d = 2 and PPO in one process, on one update thread and on two. What
    // two threads keep of one's rate is taken again just before and after each algorithm's
    // rows, the better counting: a host's phase moves within minutes, and a limit taken in
    // another phase would misstate the rows' ratios.
    for (name, algo, depth) in [("PTN d=2", Algo::Ptn, 2), ("PPO", Algo::Ppo, 0)] {
        let before = scale(learner_threads).best;
        let measured =
            bench_learner::measure_threads(task, algo, depth, &thread_counts, LEARNER_ITERATIONS)?;
        let after = scale(learner_threads).best;
        let learner_scale = before.max(after);
        if learner_threads > 1 {
            out!(
                "our kernel on {learner_threads} threads at once beside the {name} rows: \
                 {before:.2}× one thread's rate each before them, {after:.2}× after (the \
                 limits of their {learner_threads}-thread rows count {learner_scale:.2}×)"
            )?;
        }
        let cfg = &measured[0].cfg;
        let rows = cfg.minibatch_size;
        let (h, l) = (cfg.hidden_dim, cfg.latent_dim);
        // A step's FLOPs on its busiest thread: PTN's threads take shares of the rows (the
        // first share the largest), PPO's two its actor and its critic.
        let ppo = |out: usize| rows as f64 * ppo_net_flops(obs, h, out);
        let busiest = |threads: usize| match algo {
            Algo::Ppo if threads > 1 => ppo(act).max(ppo(1)),
            Algo::Ppo => ppo(act) + ppo(1),
            _ => rows.div_ceil(threads) as f64 * train_flops(obs, act, h, l, 2),
        };
        let steps_per_iteration =
            (cfg.epochs * cfg.steps_per_iteration / cfg.minibatch_size) as f64;
        let samples = cfg.steps_per_iteration as f64;
        for m in &measured {
            let together = if m.threads == 1 { 1.0 } else { learner_scale };
            let step_limit = ms(busiest(m.threads)) / together;
            let on = if m.threads == 1 {
                "1 thread".to_owned()
            } else {
                format!("{} threads", m.threads)
            };
            line(
                &format!("grad step {name}, M = {rows}, {on}"),
                m.step_ms(),
                step_limit,
                "ms",
            )?;
            // Collection on one core at physics' rate, then the update at the arithmetic limit.
            let sps_limit =
                samples / (samples / env_limit + steps_per_iteration * step_limit / 1e3);
            let sps = bench_learner::median(m.reports.iter().map(|r| r.sps).collect());
            out!(
                "{:<44} {:>9.0} /s {:>9.0} /s {:>9.2}×",
                format!("training SPS {name}, one process, {on}"),
                sps,
                sps_limit,
                sps / sps_limit
            )?;
        }
    }
    out!(
        "samples/s of training are bounded by physics alone at {:.0} ({cores} cores); \
         `ptn bench peer` sets the SPS beside Stable-Baselines3's",
        env_limit * cores as f64
    )?;
    Ok(())
}

/// Training iterations measured per update thread count (after a warm-up iteration).
const LEARNER_ITERATIONS: u64 = 3;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tree_flops_count_every_layer_of_every_level() {
        // One unit everywhere, d = 1, b = 1: the encoder 2 + 2; π's mean 2 + 2; r̂ 2 + 2 + 2;
        // f_tr 2 + 2 + 4 (its second layer sees [ŝ | â]); v̂ 2 + 2.
        assert_eq!(tree_flops(1, 1, 1, 1, 1, 1), 26.0);
        // A second level with b = 2 multiplies the parents' layers by 2 and the children's by
        // 4: the children's layers cost as the parents' of the level below them.
        let one = tree_flops(3, 2, 8, 4, 1, 2);
        let two = tree_flops(3, 2, 8, 4, 2, 2);
        assert!(two > 2.0 * one, "{one} {two}");
    }

    #[test]
    fn a_gradient_step_counts_the_unrolled_pass_three_times() {
        // d = 1, one unit everywhere: the encoder 2 + 2, no transition, π's mean 2 + 2, r̂ on
        // [ŝ | a] 4 + 2, v̂ 2 + 2; three times for the backward pass, less
        // the observation's gradient.
        assert_eq!(train_flops(1, 1, 1, 1, 1), 3.0 * 18.0 - 2.0);
        // A level deeper adds a transition (two [ŝ | a] layers, 4 each) and the three heads.
        let deeper = train_flops(1, 1, 1, 1, 2) - train_flops(1, 1, 1, 1, 1);
        assert_eq!(deeper, 3.0 * (8.0 + 4.0 + 6.0 + 4.0));
    }

    #[test]
    fn a_ppo_network_step_counts_no_observation_gradient() {
        // One unit everywhere: four layers of 2 FLOPs each, forward; three times that, less
        // the first layer's input gradient.
        assert_eq!(ppo_net_flops(1, 1, 1), 3.0 * 8.0 - 2.0);
        // Hopper's widths: the hidden layers dominate, and the actor's three outputs cost
        // more than the critic's one.
        let (actor, critic) = (ppo_net_flops(11, 128, 3), ppo_net_flops(11, 128, 1));
        let hidden_only = 3.0 * 2.0 * dense(1.0, 128, 128);
        assert!(
            critic > hidden_only && actor < 1.1 * hidden_only,
            "{actor} {critic}"
        );
        assert_eq!(actor - critic, 3.0 * dense(1.0, 128, 2));
    }
}
