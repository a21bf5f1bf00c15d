//! How far one learner scales out: recorded, valid segments replayed from N concurrent actor
//! streams, each registered as its own actor, into a learner in a process of its own (so its
//! CPU and memory are its own). The learner serves as `ptn train --listen` does, with the
//! trainer replaced by a drain that takes each iteration's batch through the trainer's own
//! call and learns nothing: what is measured is what taking segments in costs, and the
//! trainer's own rate is measured apart, so the two limits on how many actors one learner can
//! feed stand side by side.

use std::io::{BufRead, BufReader, Read};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Parser;
use clap::builder::TypedValueParser;
use ptn_learner::server::{Bound, Options};
use ptn_learner::{Mode, registry};
use ptn_model::{Algo, Config};
use ptn_process::out;
use ptn_proto::learner_client::LearnerClient;
use ptn_proto::{LearnerStatusRequest, LearnerStatusResponse, Protocol, RegisterRequest};
use ptn_segment::Segment;
use ptn_tasks::TaskId;
use ptn_train::trainer::SegmentSource;
use ptn_transport::Tag;
use ptn_transport::shm::{ActorPorts, MAX_ACTORS};

use crate::bench_distributed::status_mb;
use crate::bench_learner::{median, warm_trainer};

#[derive(Parser)]
pub struct Args {
    #[arg(long, default_value = "Hopper-v4", value_parser = TaskId::parse)]
    env: TaskId,
    /// Concurrent actor streams, one row each (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "1,4,16,64,256",
          value_parser = clap::value_parser!(u64).range(1..=registry::MAX_REGISTRATIONS as u64).map(|v| v as usize))]
    streams: Vec<usize>,
    /// Seconds each row is measured, after a one-second warm-up.
    #[arg(long, default_value_t = 5.0, value_parser = window_seconds)]
    seconds: f64,
    /// gRPC rows only (no shared-memory rows).
    #[arg(long)]
    grpc_only: bool,
}

fn window_seconds(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && (0.1..=600.0).contains(&v) => Ok(v),
        _ => Err(format!("must be a number of seconds in 0.1..=600, got {s}")),
    }
}

/// The learner's side, started by `ptn bench ingest` in a process of its own.
#[derive(Parser)]
pub struct LearnerArgs {
    #[arg(long, value_parser = TaskId::parse)]
    env: TaskId,
}

/// The run a learner serves here: PTN d = 2 with the paper's settings, one environment per
/// actor, so each segment is one actor's T = 2048 steps.
fn config(env: TaskId) -> Config {
    Config {
        env,
        algo: Algo::Ptn,
        depth: 2,
        eval_every: 0,
        ..Config::default()
    }
}

/// Serves like `ptn train --listen` on a loopback port (gRPC and shared memory), printing
/// `<address> <shared-memory key>` on its first line, and drains every batch as the trainer
/// takes it, without learning, until its standard input closes (its parent ended or died).
pub fn serve_learner(args: LearnerArgs) -> Result<()> {
    let cfg = config(args.env);
    let opts = Options {
        listen: "127.0.0.1:0".parse()?,
        // Nothing is published, so every segment of version 0 stays acceptable.
        mode: Mode::Async { max_staleness: 0 },
        sync_wait_ms: 0,
        token: None,
        max_message_mib: 64,
        shm: true,
        metrics_listen: None,
        lease: registry::DEFAULT_LEASE,
        tls: Default::default(),
    };
    let bound = Bound::new(&opts)?;
    let mut source = bound.source();
    let serving = bound.serve(&opts, &cfg, args.env.act_dim())?;
    out!("{} {}", serving.local, serving.shm_key)?;
    std::thread::spawn(|| {
        let _ = std::io::copy(&mut std::io::stdin(), &mut std::io::sink());
        std::process::exit(0);
    });
    loop {
        source.next_batch(0, cfg.steps_per_iteration)?;
    }
}

/// The learner process, ended when this is dropped (its standard input closes).
struct LearnerProcess {
    child: Child,
    addr: String,
    shm_key: String,
    log: tempfile::NamedTempFile,
}

impl LearnerProcess {
    fn start(env: TaskId) -> Result<LearnerProcess> {
        let log = tempfile::NamedTempFile::new()?;
        let mut child = Command::new(std::env::current_exe()?)
            .args(["bench", "ingest-learner", "--env", env.name()])
            .env("RUST_LOG", "warn")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(log.reopen()?)
            .spawn()
            .context("starting the learner process")?;
        let mut line = String::new();
        BufReader::new(child.stdout.take().expect("piped"))
            .read_line(&mut line)
            .context("reading the learner's address")?;
        let mut learner = LearnerProcess {
            child,
            addr: String::new(),
            shm_key: String::new(),
            log,
        };
        let Some((addr, key)) = line.trim().split_once(' ') else {
            bail!("the learner process did not start:\n{}", learner.log_text());
        };
        learner.addr = format!("http://{addr}");
        learner.shm_key = key.to_owned();
        Ok(learner)
    }

    fn log_text(&self) -> String {
        let mut text = String::new();
        let _ = self
            .log
            .reopen()
            .and_then(|mut f| f.read_to_string(&mut text));
        text
    }

    /// CPU seconds (user + system) the process has used so far.
    fn cpu_seconds(&self) -> Result<f64> {
        let stat = std::fs::read_to_string(format!("/proc/{}/stat", self.child.id()))?;
        // The fields after the command name: utime and stime are the 12th and 13th.
        let fields: Vec<&str> = stat[stat.rfind(')').context("/proc stat")? + 2..]
            .split_whitespace()
            .collect();
        let ticks: f64 = fields[11].parse::<f64>()? + fields[12].parse::<f64>()?;
        // SAFETY: sysconf has no preconditions.
        Ok(ticks / unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64)
    }

    /// (resident, peak resident) memory in MB.
    fn memory_mb(&self) -> Result<(f64, f64)> {
        let pid = self.child.id();
        let field = |name| status_mb(pid, name).with_context(|| format!("{name} of the learner"));
        Ok((field("VmRSS")?, field("VmHWM")?))
    }
}

impl Drop for LearnerProcess {
    /// Closes its standard input, which ends it; kills it if it has not ended within 5 s.
    fn drop(&mut self) {
        drop(self.child.stdin.take());
        let until = Instant::now() + Duration::from_secs(5);
        while matches!(self.child.try_wait(), Ok(None)) {
            if Instant::now() >= until {
                let _ = self.child.kill();
                let _ = self.child.wait();
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

#[derive(Clone, Copy, PartialEq)]
enum Transport {
    Grpc,
    Shm,
}

/// One row: N streams for the window.
struct Row {
    accepted: f64,
    latencies: Vec<f64>,
    learner_cores: f64,
    generator_cores: f64,
    rss_mb: f64,
}

/// This process's CPU seconds so far (the load generator's).
fn own_cpu_seconds() -> f64 {
    // SAFETY: getrusage writes the struct it is given.
    let usage = unsafe {
        let mut usage = std::mem::zeroed::<libc::rusage>();
        libc::getrusage(libc::RUSAGE_SELF, &mut usage);
        usage
    };
    let seconds = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 / 1e6;
    seconds(usage.ru_utime) + seconds(usage.ru_stime)
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

pub fn run(args: Args) -> Result<()> {
    let cfg = config(args.env);
    let steps = cfg.horizon();
    let (segments, actor_rate) = record(&cfg)?;
    let bytes = prost::Message::encoded_len(&ptn_transport::encode_segment(
        &segments[0],
        "ingest",
        args.env,
        Tag::default(),
    ));
    let learn_rate = trainer_rate(&cfg)?;
    let learner = LearnerProcess::start(args.env)?;
    out!(
        "ingest into one learner process (served as `ptn train --listen` does, its trainer replaced by a drain that takes each batch as the trainer does), {} segments of {steps} steps × 1 environment ({:.1} kB over gRPC), each stream its own registered actor, {:.1} s per row after 1 s of warm-up; gRPC: one UploadSegments call per segment on the stream's own connection, latency to its summary (decoded, checked, admitted, queued); shared memory: one send per segment, latency to its delivery:",
        args.env,
        bytes as f64 / 1e3,
        args.seconds
    )?;
    out!(
        "{:<10} {:>7} {:>14} {:>9} {:>12} {:>12} {:>14} {:>11} {:>16}",
        "transport",
        "streams",
        "accepted seg/s",
        "MB/s",
        "latency p50",
        "latency p99",
        "learner cores",
        "learner MB",
        "generator cores"
    )?;
    let segments = Arc::new(segments);
    let mut best = [0.0f64; 2];
    for transport in [Transport::Grpc, Transport::Shm] {
        if transport == Transport::Shm && args.grpc_only {
            continue;
        }
        for &n in &args.streams {
            let name = match transport {
                Transport::Grpc => "gRPC",
                Transport::Shm => "shm",
            };
            if transport == Transport::Shm && n > MAX_ACTORS {
                out!(
                    "{name:<10} {n:>7} skipped: the shared-memory plane takes at most {MAX_ACTORS} actors"
                )?;
                continue;
            }
            let row = measure(&learner, &segments, args.env, transport, n, args.seconds)?;
            let mut latencies = row.latencies;
            latencies.sort_by(f64::total_cmp);
            out!(
                "{name:<10} {n:>7} {:>14.0} {:>9.1} {:>9.3} ms {:>9.3} ms {:>14.2} {:>11.0} {:>16.2}",
                row.accepted,
                row.accepted * bytes as f64 / 1e6,
                1e3 * percentile(&latencies, 0.5),
                1e3 * percentile(&latencies, 0.99),
                row.learner_cores,
                row.rss_mb,
                row.generator_cores
            )?;
            let slot = &mut best[(transport == Transport::Shm) as usize];
            *slot = slot.max(row.accepted);
        }
    }
    let (_, peak) = learner.memory_mb()?;
    out!("learner peak resident memory over all rows: {peak:.0} MB")?;
    out!(
        "one actor here (the behaviour policy stepping {} in one environment on one core) makes {actor_rate:.2} segments/s; the trainer (PTN d = 2 update of one iteration, one process) learns from {:.0} samples/s = {:.2} segments/s",
        args.env,
        learn_rate,
        learn_rate / steps as f64
    )?;
    let feeds = |rate: f64| rate / actor_rate;
    let shm = if args.grpc_only || best[1] == 0.0 {
        String::new()
    } else {
        format!(
            ", {:.0} over shared memory ({:.0} segments/s)",
            feeds(best[1]),
            best[1]
        )
    };
    out!(
        "one learner's ingest feeds {:.0} such actors over gRPC ({:.0} segments/s at its best row){shm}; its trainer learns from what {:.1} of them make",
        feeds(best[0]),
        best[0],
        feeds(learn_rate / steps as f64)
    )?;
    Ok(())
}

/// Segments timed for the actor's rate, after one that warms the collector.
const TIMED_SEGMENTS: usize = 8;

/// Consecutive segments of the behaviour policy on the task (replayed in turn), and the
/// collector's segments/s over all but the first.
fn record(cfg: &Config) -> Result<(Vec<Segment>, f64)> {
    let env = cfg.env;
    let updater = ptn_train::update::Updater::new(cfg, env.obs_dim(), env.act_dim());
    let mut collector = ptn_sample::Collector::new(cfg, 0, 0)?;
    collector.set_weights(0, &updater.weights())?;
    let mut segments = vec![collector.collect(cfg.horizon())?];
    let started = Instant::now();
    for _ in 0..TIMED_SEGMENTS {
        segments.push(collector.collect(cfg.horizon())?);
    }
    Ok((
        segments,
        TIMED_SEGMENTS as f64 / started.elapsed().as_secs_f64(),
    ))
}

/// Samples/s the trainer's update learns from: the median of three iterations' update times
/// after a warm-up.
fn trainer_rate(cfg: &Config) -> Result<f64> {
    let scratch = tempfile::tempdir()?;
    let cfg = Config {
        total_steps: 4 * cfg.steps_per_iteration as u64,
        checkpoint_every: 1_000_000,
        ..cfg.clone()
    };
    let samples = cfg.steps_per_iteration as f64;
    let mut trainer = warm_trainer(cfg, &scratch.path().join("run"))?;
    let updates = (0..3)
        .map(|_| Ok(trainer.iteration_step()?.update_seconds))
        .collect::<Result<Vec<f64>>>()?;
    Ok(samples / median(updates))
}

/// Runs `n` streams for a warm-up second and the window, and reads the learner's counters,
/// CPU and memory at the window's ends.
fn measure(
    learner: &LearnerProcess,
    segments: &Arc<Vec<Segment>>,
    task: TaskId,
    transport: Transport,
    n: usize,
    seconds: f64,
) -> Result<Row> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let addr = learner.addr.clone();
    let outcome = runtime.block_on(async {
        let mut status = LearnerClient::new(
            tonic::transport::Endpoint::from_shared(addr.clone())?
                .connect()
                .await?,
        );
        let registrations = register(&mut status, n).await?;
        let warm_until = Instant::now() + Duration::from_secs(1);
        let until = warm_until + Duration::from_secs_f64(seconds);
        let streams: Vec<_> = registrations
            .into_iter()
            .enumerate()
            .map(|(i, registration)| {
                let (addr, segments, key) =
                    (addr.clone(), segments.clone(), learner.shm_key.clone());
                let stream = Stream {
                    actor_id: format!("ingest-{i}"),
                    registration,
                    task,
                    warm_until,
                    until,
                };
                match transport {
                    Transport::Grpc => {
                        tokio::spawn(async move { stream.grpc(&addr, &segments).await })
                    }
                    Transport::Shm => {
                        tokio::task::spawn_blocking(move || stream.shm(&key, &segments))
                    }
                }
            })
            .collect();
        tokio::time::sleep_until(warm_until.into()).await;
        let first = Sample::take(&mut status, learner).await?;
        tokio::time::sleep_until(until.into()).await;
        let last = Sample::take(&mut status, learner).await?;
        let mut latencies = Vec::new();
        for stream in streams {
            latencies.extend(stream.await??);
        }
        let status = learner_status(&mut status).await?;
        anyhow::Ok((first, last, latencies, status))
    });
    runtime.shutdown_timeout(Duration::from_secs(1));
    let (first, last, latencies, status) = match outcome {
        Ok(outcome) => outcome,
        Err(err) => bail!("{err:#}; the learner's log:\n{}", learner.log_text()),
    };
    if status.segments_rejected > 0 || status.segments_lost > 0 {
        bail!(
            "the learner rejected {} and lost {} of the valid segments sent; its log:\n{}",
            status.segments_rejected,
            status.segments_lost,
            learner.log_text()
        );
    }
    if latencies.is_empty() {
        bail!("no segment was sent within the {seconds} s window");
    }
    let wall = last.at.duration_since(first.at).as_secs_f64();
    Ok(Row {
        accepted: (last.accepted - first.accepted) as f64 / wall,
        latencies,
        learner_cores: (last.learner_cpu - first.learner_cpu) / wall,
        generator_cores: (last.own_cpu - first.own_cpu) / wall,
        rss_mb: learner.memory_mb()?.0,
    })
}

async fn learner_status(
    client: &mut LearnerClient<tonic::transport::Channel>,
) -> Result<LearnerStatusResponse> {
    Ok(client
        .status(LearnerStatusRequest {
            protocol: Protocol::V1 as i32,
        })
        .await?
        .into_inner())
}

/// `n` registrations of one environment each, as actors make them.
async fn register(
    client: &mut LearnerClient<tonic::transport::Channel>,
    n: usize,
) -> Result<Vec<u64>> {
    let mut ids = Vec::with_capacity(n);
    for i in 0..n {
        let response = client
            .register(RegisterRequest {
                protocol: Protocol::V1 as i32,
                actor_id: format!("ingest-{i}"),
                num_envs: 1,
                ..Default::default()
            })
            .await?
            .into_inner();
        ids.push(response.registration_id);
    }
    Ok(ids)
}

/// The learner's counters and both processes' CPU at one moment.
struct Sample {
    at: Instant,
    accepted: u64,
    learner_cpu: f64,
    own_cpu: f64,
}

impl Sample {
    async fn take(
        client: &mut LearnerClient<tonic::transport::Channel>,
        learner: &LearnerProcess,
    ) -> Result<Sample> {
        let at = Instant::now();
        let (learner_cpu, own_cpu) = (learner.cpu_seconds()?, own_cpu_seconds());
        let accepted = learner_status(client).await?.segments_accepted;
        Ok(Sample {
            at,
            accepted,
            learner_cpu,
            own_cpu,
        })
    }
}

/// One replaying actor: its segments numbered 0, 1, 2, ... as an actor numbers them.
struct Stream {
    actor_id: String,
    registration: u64,
    task: TaskId,
    warm_until: Instant,
    until: Instant,
}

impl Stream {
    fn tag(&self, sequence: u64) -> Tag {
        Tag {
            registration: self.registration,
            sequence,
        }
    }

    /// Latencies (s) of the uploads started in the window, one call per segment on this
    /// actor's own connection.
    async fn grpc(self, addr: &str, segments: &[Segment]) -> Result<Vec<f64>> {
        let channel = tonic::transport::Endpoint::from_shared(addr.to_owned())?
            .connect()
            .await?;
        let mut client = LearnerClient::new(channel).max_encoding_message_size(64 << 20);
        // Encoded once; only the tag changes from message to message (the arrays are shared).
        let messages: Vec<_> = segments
            .iter()
            .map(|s| ptn_transport::encode_segment(s, &self.actor_id, self.task, Tag::default()))
            .collect();
        let mut latencies = Vec::new();
        let mut sequence = 0u64;
        while Instant::now() < self.until {
            let mut message = messages[sequence as usize % messages.len()].clone();
            (message.registration_id, message.sequence) = (self.registration, sequence);
            let started = Instant::now();
            client
                .upload_segments(tokio_stream::once(message))
                .await
                .with_context(|| format!("{} uploading segment {sequence}", self.actor_id))?;
            if started >= self.warm_until {
                latencies.push(started.elapsed().as_secs_f64());
            }
            sequence += 1;
        }
        Ok(latencies)
    }

    /// Latencies (s) of the sends started in the window, each written straight into shared
    /// memory and delivered to the learner's receive queue (a full queue holds the send).
    fn shm(self, key: &str, segments: &[Segment]) -> Result<Vec<f64>> {
        let ports = ActorPorts::open(key, Default::default()).map_err(anyhow::Error::msg)?;
        let mut latencies = Vec::new();
        let mut sequence = 0u64;
        while Instant::now() < self.until {
            let started = Instant::now();
            ports
                .send_segment(
                    &segments[sequence as usize % segments.len()],
                    self.task,
                    self.tag(sequence),
                )
                .map_err(anyhow::Error::msg)?;
            if started >= self.warm_until {
                latencies.push(started.elapsed().as_secs_f64());
            }
            sequence += 1;
        }
        Ok(latencies)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn percentiles_pick_the_nearest_rank() {
        let xs: Vec<f64> = (0..101).map(f64::from).collect();
        assert_eq!(super::percentile(&xs, 0.5), 50.0);
        assert_eq!(super::percentile(&xs, 0.99), 99.0);
        assert_eq!(super::percentile(&[3.0], 0.99), 3.0);
    }

    #[test]
    fn window_seconds_are_checked() {
        assert!(super::window_seconds("2.5").is_ok());
        for bad in ["0", "-1", "nan", "inf", "1000", "x"] {
            assert!(super::window_seconds(bad).is_err(), "{bad}");
        }
    }
}
