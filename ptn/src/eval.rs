//! `ptn eval`: a command-line client of the evaluator service.

use std::io::Write;

use anyhow::{Context, Result, bail};
use clap::{Args as ClapArgs, Parser, Subcommand};
use ptn_proto::evaluator_client::EvaluatorClient;
use ptn_proto::{ActRequest, EvaluateRequest, Matrix, Protocol, StatusRequest, TreeParams, policy};
use tonic::transport::Channel;

#[derive(Parser)]
pub struct Args {
    /// The evaluator's address: http://host:port, or https://host:port with --tls-ca.
    #[arg(long, default_value = "http://127.0.0.1:50052", value_parser = ptn_transport::parse_url)]
    addr: String,
    /// File holding the shared secret the evaluator requires (else PTN_TOKEN, else none).
    #[arg(long)]
    token_file: Option<std::path::PathBuf>,
    #[command(flatten)]
    tls: ptn_transport::tls::ClientTls,
    /// Give up on an answer after this long, milliseconds [default: 30 000 for status and
    /// act; none for evaluate, whose episodes take as long as they take]. Reaching the
    /// evaluator is given at most 10 s either way.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    timeout_ms: Option<u64>,
    #[command(subcommand)]
    query: Query,
}

/// How long `ptn eval` waits to reach the evaluator: a peer that accepts the connection but
/// never answers would otherwise hold it forever.
const CONNECT_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

#[derive(Subcommand)]
enum Query {
    /// Weights version, task, uptime, queries served.
    Status,
    /// Actions for observations given on the command line.
    Act {
        /// One observation: comma-separated numbers (repeat for a batch).
        #[arg(long = "obs", required = true, allow_hyphen_values = true)]
        observations: Vec<String>,
        #[command(flatten)]
        policy: PolicyArgs,
        /// The random draws of the sample and tree policies [default: 0].
        #[arg(long)]
        seed: Option<u64>,
    },
    /// Episodes of the task with a test policy; prints each episode and the summary.
    Evaluate {
        #[arg(long)]
        task: String,
        #[arg(long, default_value_t = 10)]
        episodes: u32,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[command(flatten)]
        policy: PolicyArgs,
    },
}

#[derive(ClapArgs)]
pub struct PolicyArgs {
    /// mean, sample or tree.
    #[arg(long, default_value = "tree")]
    policy: String,
    /// Tree depth d [default: 2].
    #[arg(long)]
    depth: Option<u32>,
    /// Branches b per node [default: 5].
    #[arg(long)]
    branches: Option<u32>,
    /// The λ of the backup's mix of depths [default: 0.95].
    #[arg(long, allow_negative_numbers = true)]
    lambda: Option<f64>,
    /// pi-q or q [default: pi-q].
    #[arg(long)]
    backup: Option<String>,
}

impl PolicyArgs {
    /// The policy for planning in this process (`ptn render`), checked as the evaluator
    /// checks it (its messages naming this command's flags, not the wire's fields), with the
    /// weights' γ.
    pub(crate) fn to_local(&self, gamma: f64) -> Result<ptn_plan::agent::TestPolicy> {
        let mut policy =
            ptn_evaluator::service::parse_policy(Some(&self.to_wire()?)).map_err(|status| {
                anyhow::anyhow!("{}", status.message().replace("policy.tree.", "--"))
            })?;
        if let ptn_plan::agent::TestPolicy::Tree(params) = &mut policy {
            params.gamma = gamma;
        }
        Ok(policy)
    }

    /// How a caption names the policy: "mean", or "π-Q d2 b5".
    pub(crate) fn label(&self) -> String {
        match self.policy.as_str() {
            "tree" => format!(
                "{} d{} b{}",
                if self.backup() == "q" { "Q" } else { "π-Q" },
                self.depth(),
                self.branches()
            ),
            other => other.to_owned(),
        }
    }

    // The paper's tree: d = 2, b = 5, λ = 0.95, π-Q backup.
    fn depth(&self) -> u32 {
        self.depth.unwrap_or(2)
    }

    fn branches(&self) -> u32 {
        self.branches.unwrap_or(5)
    }

    fn backup(&self) -> &str {
        self.backup.as_deref().unwrap_or("pi-q")
    }

    fn to_wire(&self) -> Result<ptn_proto::Policy> {
        let kind = match self.policy.as_str() {
            "mean" | "sample" => {
                let tree_flags: Vec<&str> = [
                    ("--depth", self.depth.is_some()),
                    ("--branches", self.branches.is_some()),
                    ("--lambda", self.lambda.is_some()),
                    ("--backup", self.backup.is_some()),
                ]
                .into_iter()
                .filter_map(|(flag, given)| given.then_some(flag))
                .collect();
                if !tree_flags.is_empty() {
                    bail!(
                        "{}: flags of the tree policy, but --policy {} plans no tree",
                        tree_flags.join(", "),
                        self.policy
                    );
                }
                if self.policy == "mean" {
                    policy::Kind::Mean(Default::default())
                } else {
                    policy::Kind::Sample(Default::default())
                }
            }
            "tree" => {
                let backup = match self.backup() {
                    "pi-q" => ptn_proto::Backup::PiQ,
                    "q" => ptn_proto::Backup::Q,
                    other => bail!("unknown backup '{other}'; use pi-q or q"),
                };
                policy::Kind::Tree(TreeParams {
                    depth: self.depth(),
                    branches: self.branches(),
                    lambda: self.lambda.unwrap_or(0.95),
                    delta: 0.0,
                    backup: backup as i32,
                })
            }
            other => bail!("unknown policy '{other}'; use mean, sample or tree"),
        };
        Ok(ptn_proto::Policy { kind: Some(kind) })
    }
}

fn status_error(status: tonic::Status) -> anyhow::Error {
    if status.code() == tonic::Code::Unauthenticated {
        return anyhow::anyhow!(
            "the evaluator refused the call ({}): give its token with --token-file or PTN_TOKEN",
            status.message()
        );
    }
    if status.code() == tonic::Code::Unimplemented {
        return anyhow::anyhow!(
            "the server serves no evaluator (it answered Unimplemented); is --addr a learner's?"
        );
    }
    // What a plain-text HTTP/2 client hears from a TLS server (or from no gRPC server at
    // all): an h2 protocol error, or a bare transport error when the server hangs up first.
    let garbled = (status.code() == tonic::Code::Internal
        && status.message().contains("h2 protocol error"))
        || (status.code() == tonic::Code::Unknown && status.message() == "transport error");
    if garbled {
        return anyhow::anyhow!(
            "no plain-text gRPC answer ({}): if the server serves TLS, reach it at https:// \
             with --tls-ca",
            status.message()
        );
    }
    // Unavailable is the client's own word for a connection that failed or broke off: no
    // answer came.
    if status.code() == tonic::Code::Unavailable {
        return anyhow::anyhow!(
            "the call got no answer: the connection to the evaluator failed or broke off \
             (Unavailable: {})",
            status.message()
        );
    }
    anyhow::anyhow!(
        "evaluator answered {:?}: {}",
        status.code(),
        status.message()
    )
}

pub fn run(args: Args) -> Result<()> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    // The query's own mistakes are told before anything is dialled.
    match &args.query {
        Query::Status => {}
        Query::Act {
            observations,
            policy,
            seed,
        } => {
            parse_observations(observations)?;
            policy.to_wire()?;
            if seed.is_some() && policy.policy == "mean" {
                bail!(
                    "--seed draws the sample and tree policies' actions; --policy mean draws none"
                );
            }
        }
        Query::Evaluate { policy, .. } => {
            policy.to_wire()?;
        }
    }
    let limit = match args.query {
        Query::Evaluate { .. } => args.timeout_ms,
        _ => Some(args.timeout_ms.unwrap_or(30_000)),
    };
    let addr = args.addr.clone();
    let query = async move {
        let token =
            ptn_transport::load_token(args.token_file.as_deref()).map_err(anyhow::Error::msg)?;
        let auth = ptn_transport::BearerToken::new(token).map_err(anyhow::Error::msg)?;
        let endpoint = args
            .tls
            .endpoint(&args.addr, auth.is_set())
            .map_err(anyhow::Error::msg)?
            .connect_timeout(CONNECT_TIMEOUT);
        // The endpoint's limit holds for a reconnection during the query; this one for the
        // first connection, TLS handshake and all.
        let channel = tokio::time::timeout(CONNECT_TIMEOUT, endpoint.connect())
            .await
            .map_err(|_| anyhow::anyhow!("no answer in {} s", CONNECT_TIMEOUT.as_secs()))
            .and_then(|connected| connected.map_err(anyhow::Error::from))
            .with_context(|| format!("cannot reach the evaluator at {}", args.addr))?;
        let mut client =
            EvaluatorClient::with_interceptor(channel, auth).max_decoding_message_size(64 << 20);
        let mut out = std::io::stdout().lock();
        match args.query {
            Query::Status => status(&mut client, &mut out).await,
            Query::Act {
                observations,
                policy,
                seed,
            } => {
                act(
                    &mut client,
                    &mut out,
                    &observations,
                    &policy,
                    seed.unwrap_or(0),
                )
                .await
            }
            Query::Evaluate {
                task,
                episodes,
                seed,
                policy,
            } => {
                let request = EvaluateRequest {
                    protocol: PROTOCOL,
                    task,
                    episodes,
                    seed,
                    policy: Some(policy.to_wire()?),
                };
                evaluate(&mut client, &mut out, request).await
            }
        }
    };
    runtime.block_on(async move {
        match limit {
            None => query.await,
            Some(ms) => tokio::time::timeout(std::time::Duration::from_millis(ms), query)
                .await
                .map_err(|_| {
                    anyhow::anyhow!(
                        "the evaluator at {addr} did not answer in {ms} ms (--timeout-ms)"
                    )
                })?,
        }
    })
}

type Client = EvaluatorClient<
    tonic::service::interceptor::InterceptedService<Channel, ptn_transport::BearerToken>,
>;

const PROTOCOL: i32 = Protocol::V1 as i32;

async fn status(client: &mut Client, out: &mut impl Write) -> Result<()> {
    let s = client
        .status(StatusRequest { protocol: PROTOCOL })
        .await
        .map_err(status_error)?
        .into_inner();
    if s.task.is_empty() {
        writeln!(
            out,
            "weights           none loaded yet (see the server's log)"
        )?;
    } else {
        writeln!(out, "weights version   {}", s.weights_version)?;
        writeln!(out, "task              {}", s.task)?;
        writeln!(out, "algorithm         {} (plans: {})", s.algo, s.can_plan)?;
        writeln!(out, "weights source    {}", s.weights_source)?;
    }
    writeln!(out, "uptime            {:.1} s", s.uptime_seconds)?;
    writeln!(out, "queries served    {}", s.queries_served)?;
    writeln!(out, "evaluations now   {}", s.running_evaluations)?;
    Ok(())
}

async fn act(
    client: &mut Client,
    out: &mut impl Write,
    observations: &[String],
    policy: &PolicyArgs,
    seed: u64,
) -> Result<()> {
    let rows = parse_observations(observations)?;
    let cols = rows[0].len();
    let reply = client
        .act(ActRequest {
            protocol: PROTOCOL,
            observations: Some(Matrix::from_f64(rows.len(), cols, &rows.concat())),
            policy: Some(policy.to_wire()?),
            seed,
            plain_values: false,
        })
        .await
        .map_err(status_error)?
        .into_inner();
    let actions = reply.actions.context("reply without actions")?;
    anyhow::ensure!(actions.cols > 0, "the reply's actions have no columns");
    writeln!(out, "weights version {}", reply.weights_version)?;
    for row in actions.to_f32().chunks(actions.cols as usize) {
        writeln!(out, "action {}", joined(row, 5))?;
    }
    if let Some(values) = reply.root_values {
        for row in values.to_f32().chunks(values.cols as usize) {
            writeln!(out, "root values {}", joined(row, 4))?;
        }
    }
    Ok(())
}

/// Each `--obs` value as a row of numbers; all rows of one width.
fn parse_observations(observations: &[String]) -> Result<Vec<Vec<f64>>> {
    let rows: Vec<Vec<f64>> = observations
        .iter()
        .enumerate()
        .map(|(i, text)| {
            text.split(',')
                .map(|v| {
                    v.trim().parse::<f64>().with_context(|| {
                        format!(
                            "--obs #{}: {} is not a number",
                            i + 1,
                            ptn_process::quoted(v.trim())
                        )
                    })
                })
                .collect()
        })
        .collect::<Result<_>>()?;
    let cols = rows[0].len();
    if rows.iter().any(|r| r.len() != cols) {
        bail!("every --obs must have the same number of values");
    }
    Ok(rows)
}

/// `values` comma-separated with `decimals` decimals.
fn joined(values: &[f32], decimals: usize) -> String {
    values
        .iter()
        .map(|v| format!("{v:.decimals$}"))
        .collect::<Vec<_>>()
        .join(",")
}

async fn evaluate(
    client: &mut Client,
    out: &mut impl Write,
    request: EvaluateRequest,
) -> Result<()> {
    let mut stream = client
        .evaluate(request)
        .await
        .map_err(status_error)?
        .into_inner();
    while let Some(progress) = stream.message().await.map_err(status_error)? {
        if let Some(e) = progress.episode {
            writeln!(
                out,
                "episode {:>4}/{}  return {:>10.2}  length {:>4}",
                progress.episodes_done, progress.episodes_total, e.total_reward, e.length
            )?;
        }
        if let Some(s) = progress.summary {
            writeln!(
                out,
                "{} episodes: mean return {:.2} ± {:.2} (weights version {})",
                s.returns.len(),
                s.mean_return,
                s.std_return,
                s.weights_version
            )?;
        }
    }
    Ok(())
}
