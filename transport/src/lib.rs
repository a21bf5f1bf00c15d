//! Segments and weights on the wire. Every field of an arriving segment is untrusted: shapes,
//! byte lengths, NaN/Inf, flags, indices, statistics and versions are checked, and a refusal
//! names the field. Also the shared-secret check used by every server.

use ptn_proto as pb;
use ptn_segment::Segment;
use ptn_segment::normalize::RunningMeanStd;
use ptn_tasks::{Episode, MAX_EPISODE_STEPS, TaskId};
use subtle::ConstantTimeEq;

pub mod layout;
pub mod shm;
pub mod tls;

/// Which registration sent a segment, and the segment's place in that registration's
/// sequence (0, 1, 2, ...): what lets the learner refuse replays and count gaps.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Tag {
    pub registration: u64,
    pub sequence: u64,
}

/// What a receiving learner expects of every segment.
#[derive(Clone, Debug)]
pub struct Expect {
    pub task: TaskId,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub steps: usize,
    pub max_envs: usize,
    /// The newest weights version that exists.
    pub newest_version: u64,
}

/// The fewest bytes an encoded segment of `steps` steps of `envs` environments of `task`
/// takes on the wire: its observations, actions, log-probabilities and rewards as f32s, its
/// two flags a sample and each environment's last observation. Its truncated observations,
/// statistics and finished episodes come on top, a small share of a segment.
pub fn least_segment_bytes(task: TaskId, steps: usize, envs: usize) -> u64 {
    let samples = (steps * envs) as u64;
    let (obs, act) = (task.obs_dim() as u64, task.act_dim() as u64);
    samples * ((obs + act + 2) * 4 + 2) + envs as u64 * obs * 4
}

pub fn encode_segment(s: &Segment, actor_id: &str, task: TaskId, tag: Tag) -> pb::Segment {
    let n = s.samples();
    let flags = |v: &[bool]| v.iter().map(|&b| b as u8).collect::<Vec<u8>>().into();
    let truncated_rows: Vec<f32> = s
        .truncated_obs
        .iter()
        .flat_map(|(_, o)| o.iter().copied())
        .collect();
    pb::Segment {
        protocol: pb::Protocol::V1 as i32,
        actor_id: actor_id.to_owned(),
        task: task.name().to_owned(),
        weights_version: s.weights_version,
        num_envs: s.num_envs as u32,
        steps: s.steps as u32,
        obs: Some(pb::Matrix::from_f32(n, s.obs_dim, &s.obs)),
        actions: Some(pb::Matrix::from_f32(n, s.act_dim, &s.actions)),
        log_probs: Some(pb::Matrix::from_f32(n, 1, &s.log_probs)),
        rewards: Some(pb::Matrix::from_f32(n, 1, &s.rewards)),
        terminated: flags(&s.terminated),
        truncated: flags(&s.truncated),
        truncated_samples: s.truncated_obs.iter().map(|(k, _)| *k as u32).collect(),
        truncated_obs: Some(pb::Matrix::from_f32(
            s.truncated_obs.len(),
            s.obs_dim,
            &truncated_rows,
        )),
        last_obs: Some(pb::Matrix::from_f32(s.num_envs, s.obs_dim, &s.last_obs)),
        obs_stats: Some(encode_stats(&s.obs_stats)),
        return_stats: Some(encode_stats(&s.return_stats)),
        episodes: s
            .episodes
            .iter()
            .map(|(t, e)| pb::FinishedEpisode {
                step: *t as u32,
                env: e.env as u32,
                total_reward: e.total_reward,
                length: e.length as u32,
                truncated: e.truncated,
            })
            .collect(),
        registration_id: tag.registration,
        sequence: tag.sequence,
    }
}

/// The tag a segment message carries (checked by the learner's registry, not here).
pub fn segment_tag(m: &pb::Segment) -> Tag {
    Tag {
        registration: m.registration_id,
        sequence: m.sequence,
    }
}

fn encode_stats(s: &RunningMeanStd) -> pb::Stats {
    pb::Stats {
        count: s.count,
        mean: Some(pb::Matrix::from_f64(1, s.dim(), &s.mean)),
        var: Some(pb::Matrix::from_f64(1, s.dim(), &s.var)),
    }
}

fn matrix<'a>(m: &'a Option<pb::Matrix>, field: &'static str) -> Result<&'a pb::Matrix, String> {
    m.as_ref().ok_or_else(|| format!("{field} is missing"))
}

/// Checks a matrix's shape exactly and returns its finite values at full precision.
fn values_f64(
    m: &Option<pb::Matrix>,
    field: &'static str,
    rows: usize,
    cols: usize,
) -> Result<Vec<f64>, String> {
    let m = matrix(m, field)?;
    if m.rows as usize != rows {
        return Err(format!("{field}: expected {rows} rows, got {}", m.rows));
    }
    if rows == 0 {
        return Ok(Vec::new());
    }
    m.to_f64_checked(field, cols, rows)
        .map_err(|e| e.to_string())
}

/// The magnitude a segment's sample values (observations, actions, log-probabilities,
/// rewards) must stay below: 2^50 (1.1e15), far beyond what any task's physics produces
/// (MuJoCo resets a simulation whose accelerations pass 1e10), and small enough that the
/// learner's f32 advantages (discounted sums of rewards, their squares summed over an
/// iteration) stay finite: one reward of 3e38 made them NaN and voided every gradient step of
/// the iteration its segment joined. A power of two, so that the shared-memory check tests it
/// in the bits.
pub const SAMPLE_LIMIT: f32 = 1_125_899_906_842_624.0;

/// Like [`values_f64`], for the sample arrays (sent as f32), each value below
/// [`SAMPLE_LIMIT`] in magnitude. An array of no rows may be left out, as proto3 senders
/// leave empty messages out.
fn values(
    m: &Option<pb::Matrix>,
    field: &'static str,
    rows: usize,
    cols: usize,
) -> Result<Vec<f32>, String> {
    if rows == 0 && m.is_none() {
        return Ok(Vec::new());
    }
    let m = matrix(m, field)?;
    if m.rows as usize != rows {
        return Err(format!("{field}: expected {rows} rows, got {}", m.rows));
    }
    if rows == 0 {
        return Ok(Vec::new());
    }
    m.to_f32_below(field, cols, rows, SAMPLE_LIMIT)
        .map_err(|e| e.to_string())
}

/// Whether `v` is no usable sample value: NaN, or of magnitude [`SAMPLE_LIMIT`] or more.
pub(crate) fn unusable(v: f32) -> bool {
    v.is_nan() || v.abs() >= SAMPLE_LIMIT
}

/// What every sample value must be, in refusals.
pub(crate) const BELOW_LIMIT: &str = "sample values must be finite and of magnitude below 2^50";

fn flags(bytes: &[u8], field: &'static str, n: usize) -> Result<Vec<bool>, String> {
    if bytes.len() != n {
        return Err(format!(
            "{field}: expected {n} bytes (one per sample), got {}",
            bytes.len()
        ));
    }
    // One branch-free pass to check, one to convert (both vectorise); the bad index is
    // looked up only on failure.
    if bytes.iter().fold(0u8, |bad, &b| bad | (b > 1) as u8) != 0 {
        return Err(match bytes.iter().position(|&b| b > 1) {
            Some(i) => format!("{field}[{i}] is {}; flags are 0 or 1", bytes[i]),
            // Shared memory that its sender changed again since.
            None => format!("{field} holds a byte other than 0 or 1"),
        });
    }
    Ok(bytes.iter().map(|&b| b == 1).collect())
}

/// `field`'s statistics; `parts` name its mean and variance in refusals.
fn decode_stats(
    s: &Option<pb::Stats>,
    field: &'static str,
    parts: [&'static str; 2],
    dim: usize,
    samples: usize,
) -> Result<RunningMeanStd, String> {
    let s = s.as_ref().ok_or_else(|| format!("{field} is missing"))?;
    let mean = values_f64(&s.mean, parts[0], 1, dim)?;
    let var = values_f64(&s.var, parts[1], 1, dim)?;
    checked_stats(field, mean, var, s.count, samples)
}

/// The largest magnitude a segment's statistics may hold: far beyond any task's raw
/// observations or discounted returns, and small enough that the learner's running
/// statistics stay finite however many segments it folds in.
pub const STATS_LIMIT: f64 = 1e9;

/// A segment's statistics of `samples` samples, or why they would poison the learner's: the
/// learner folds them into the normaliser it publishes with every weights version, so one
/// extreme value would make every later version's statistics non-finite, which actors and
/// evaluators refuse. An honest collector counts each sample once (or none, for returns
/// when rewards are not scaled).
pub(crate) fn checked_stats(
    field: &str,
    mean: Vec<f64>,
    var: Vec<f64>,
    count: f64,
    samples: usize,
) -> Result<RunningMeanStd, String> {
    if !(0.0..=samples as f64).contains(&count) {
        return Err(format!(
            "{field}.count must lie in 0..={samples} (the segment's samples), got {count}"
        ));
    }
    if let Some(i) = mean
        .iter()
        .position(|m| m.is_nan() || m.abs() > STATS_LIMIT)
    {
        return Err(format!(
            "{field}.mean[{i}] is {:e}; means must lie within ±{STATS_LIMIT:e}",
            mean[i]
        ));
    }
    if let Some(i) = var
        .iter()
        .position(|v| !(0.0..=STATS_LIMIT * STATS_LIMIT).contains(v))
    {
        return Err(format!(
            "{field}.var[{i}] is {:e}; variances must lie in 0..={:e}",
            var[i],
            STATS_LIMIT * STATS_LIMIT
        ));
    }
    Ok(RunningMeanStd { mean, var, count })
}

/// The longest actor id a learner keeps: an id names its actor in logs, nothing more.
pub const MAX_ACTOR_ID_BYTES: usize = 128;

/// Refuses an actor id that would flood or forge the learner's logs: longer than
/// [`MAX_ACTOR_ID_BYTES`], or holding a control character (a newline starts a fake log line).
pub fn check_actor_id(id: &str) -> Result<(), String> {
    if id.is_empty() {
        return Err("actor_id is empty; an actor names itself".to_owned());
    }
    if id.len() > MAX_ACTOR_ID_BYTES {
        return Err(format!(
            "actor_id is {} bytes; at most {MAX_ACTOR_ID_BYTES}",
            id.len()
        ));
    }
    if let Some(c) = id.chars().find(|c| c.is_control()) {
        return Err(format!("actor_id holds the control character {c:?}"));
    }
    Ok(())
}

/// The checks of a segment's identity and size, shared by both encodings.
fn check_header(
    task: TaskId,
    version: u64,
    envs: usize,
    steps: usize,
    expect: &Expect,
) -> Result<(), String> {
    if task != expect.task {
        return Err(format!(
            "task: this learner trains {}, the segment is from {task}",
            expect.task
        ));
    }
    if version > expect.newest_version {
        return Err(format!(
            "weights_version {version} is unknown: the newest is {}",
            expect.newest_version
        ));
    }
    if envs == 0 || envs > expect.max_envs {
        return Err(format!(
            "num_envs must lie in 1..={}, got {envs}",
            expect.max_envs
        ));
    }
    if steps != expect.steps {
        return Err(format!(
            "steps: this learner takes segments of {} steps, got {steps}",
            expect.steps
        ));
    }
    Ok(())
}

/// The `i`-th truncated sample `k` must name a sample flagged truncated and come after the
/// one before it, `previous` (each truncation is listed once, in sample order).
fn check_truncated_sample(
    i: usize,
    k: usize,
    previous: Option<u32>,
    truncated: &[bool],
) -> Result<(), String> {
    if k >= truncated.len() || !truncated[k] {
        return Err(format!(
            "truncated_samples[{i}] = {k} is not a truncated sample"
        ));
    }
    match previous {
        Some(p) if p as usize >= k => Err(format!(
            "truncated_samples[{i}] = {k} does not follow {p}: the list must rise strictly"
        )),
        _ => Ok(()),
    }
}

/// A finished episode must end inside the segment with a return its length of rewards could
/// sum to (each below [`SAMPLE_LIMIT`]), where the segment's flags end one, and last as long
/// as an episode can; gives its step. The learner logs, averages and plots these records:
/// these checks hold an actor to records an honest one could send (the returns themselves it
/// cannot check).
pub(crate) fn check_episode(
    i: usize,
    step: u32,
    episode: &Episode,
    (steps, envs): (usize, usize),
    terminated: &[bool],
    truncated: &[bool],
) -> Result<usize, String> {
    let (step, env) = (step as usize, episode.env);
    if step >= steps || env >= envs {
        return Err(format!(
            "episodes[{i}] names a step or environment outside the segment"
        ));
    }
    if !(1..=MAX_EPISODE_STEPS).contains(&episode.length) {
        return Err(format!(
            "episodes[{i}].length is {}; an episode lasts 1..={MAX_EPISODE_STEPS} steps",
            episode.length
        ));
    }
    let most = SAMPLE_LIMIT as f64 * episode.length as f64;
    if episode.total_reward.is_nan() || episode.total_reward.abs() >= most {
        return Err(format!(
            "episodes[{i}].total_reward is {:e}; {} rewards, each below 2^50, sum to less than {most:e}",
            episode.total_reward, episode.length
        ));
    }
    let k = step * envs + env;
    if !(terminated[k] || truncated[k]) {
        return Err(format!(
            "episodes[{i}] ends at step {step} of environment {env}, where the segment's flags \
             end no episode"
        ));
    }
    if episode.truncated == terminated[k] {
        return Err(format!(
            "episodes[{i}].truncated is {}, but the segment's flags say the episode {}",
            episode.truncated,
            if terminated[k] {
                "terminated"
            } else {
                "was truncated"
            }
        ));
    }
    Ok(step)
}

/// The records come in the order their episodes ended, one for each ended sample: a second
/// record of the same sample would count one episode twice in the training curve.
fn check_episode_order(episodes: &[(usize, Episode)], envs: usize) -> Result<(), String> {
    let sample = |(step, e): &(usize, Episode)| step * envs + e.env;
    match episodes
        .windows(2)
        .position(|w| sample(&w[1]) <= sample(&w[0]))
    {
        Some(i) => Err(format!(
            "episodes[{}] does not come after episodes[{i}]: one record for each ended sample, \
             in sample order",
            i + 1
        )),
        None => Ok(()),
    }
}

/// Checks an arriving segment against `expect` and converts it, or says what is wrong.
pub fn decode_segment(m: &pb::Segment, expect: &Expect) -> Result<Segment, String> {
    if m.protocol != pb::Protocol::V1 as i32 {
        return Err(format!(
            "protocol: this learner speaks PROTOCOL_V1 (1), the segment says {}",
            m.protocol
        ));
    }
    let task: TaskId = m.task.parse().map_err(|e| format!("task: {e}"))?;
    let (envs, steps) = (m.num_envs as usize, m.steps as usize);
    check_header(task, m.weights_version, envs, steps, expect)?;
    let n = envs * steps;
    let (obs_dim, act_dim) = (expect.obs_dim, expect.act_dim);
    let terminated = flags(&m.terminated, "terminated", n)?;
    let truncated = flags(&m.truncated, "truncated", n)?;
    let truncated_rows = values(
        &m.truncated_obs,
        "truncated_obs",
        m.truncated_samples.len(),
        obs_dim,
    )?;
    let mut truncated_obs = Vec::with_capacity(m.truncated_samples.len());
    for (i, &k) in m.truncated_samples.iter().enumerate() {
        let previous = i.checked_sub(1).map(|j| m.truncated_samples[j]);
        let k = k as usize;
        check_truncated_sample(i, k, previous, &truncated)?;
        truncated_obs.push((k, truncated_rows[i * obs_dim..(i + 1) * obs_dim].to_vec()));
    }
    // As the fixed layout: no more episodes can finish than there are samples.
    if m.episodes.len() > n {
        return Err(format!(
            "episodes: {} finished episodes in {n} samples",
            m.episodes.len()
        ));
    }
    let episodes = m
        .episodes
        .iter()
        .enumerate()
        .map(|(i, e)| {
            let episode = Episode {
                env: e.env as usize,
                total_reward: e.total_reward,
                length: e.length as usize,
                truncated: e.truncated,
            };
            let step = check_episode(i, e.step, &episode, (steps, envs), &terminated, &truncated)?;
            Ok((step, episode))
        })
        .collect::<Result<Vec<_>, String>>()?;
    check_episode_order(&episodes, envs)?;
    Ok(Segment {
        weights_version: m.weights_version,
        num_envs: envs,
        steps,
        obs_dim,
        act_dim,
        obs: values(&m.obs, "obs", n, obs_dim)?.into(),
        actions: values(&m.actions, "actions", n, act_dim)?.into(),
        log_probs: values(&m.log_probs, "log_probs", n, 1)?.into(),
        rewards: values(&m.rewards, "rewards", n, 1)?.into(),
        terminated,
        truncated,
        truncated_obs,
        last_obs: values(&m.last_obs, "last_obs", envs, obs_dim)?.into(),
        obs_stats: decode_stats(
            &m.obs_stats,
            "obs_stats",
            ["obs_stats.mean", "obs_stats.var"],
            obs_dim,
            n,
        )?,
        return_stats: decode_stats(
            &m.return_stats,
            "return_stats",
            ["return_stats.mean", "return_stats.var"],
            1,
            n,
        )?,
        episodes,
    })
}

/// Checks a request's `authorization: Bearer <token>` against the shared secret in constant
/// time. No configured token means every request passes.
#[derive(Clone)]
pub struct TokenCheck {
    token: Option<Vec<u8>>,
}

impl TokenCheck {
    pub fn new(token: Option<String>) -> Self {
        TokenCheck {
            token: token.map(|t| t.into_bytes()),
        }
    }

    #[allow(clippy::result_large_err)]
    pub fn check(&self, request: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        let Some(expected) = &self.token else {
            return Ok(request);
        };
        let header = request.metadata().get("authorization").ok_or_else(|| {
            tonic::Status::unauthenticated("missing authorization: Bearer <token>")
        })?;
        let given = header
            .to_str()
            .ok()
            .and_then(bearer_credentials)
            .ok_or_else(|| {
                tonic::Status::unauthenticated(
                    "the authorization header is not of the form Bearer <token>",
                )
            })?;
        if given.as_bytes().ct_eq(expected).into() {
            Ok(request)
        } else {
            Err(tonic::Status::unauthenticated("wrong token"))
        }
    }
}

/// The credentials of an `authorization: Bearer <token>` value; the scheme's name is
/// case-insensitive and one or more spaces may follow it (RFC 6750 §2.1, RFC 9110 §11.1).
fn bearer_credentials(value: &str) -> Option<&str> {
    let (scheme, credentials) = value.split_once(' ')?;
    scheme
        .eq_ignore_ascii_case("bearer")
        .then(|| credentials.trim_start_matches(' '))
}

/// Adds `authorization: Bearer <token>` to every call a client makes, when a token is set.
#[derive(Clone)]
pub struct BearerToken(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl BearerToken {
    pub fn new(token: Option<String>) -> Result<Self, String> {
        token
            .map(|t| {
                format!("Bearer {t}")
                    .parse()
                    .map_err(|_| "the token is not valid ASCII".to_owned())
            })
            .transpose()
            .map(BearerToken)
    }
}

impl BearerToken {
    /// Whether a token is sent (and must then not cross a network in clear text).
    pub fn is_set(&self) -> bool {
        self.0.is_some()
    }
}

impl tonic::service::Interceptor for BearerToken {
    fn call(
        &mut self,
        mut request: tonic::Request<()>,
    ) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.0 {
            request
                .metadata_mut()
                .insert("authorization", value.clone());
        }
        Ok(request)
    }
}

/// A `--max-message-mib` value: at least 1 (0 refuses every message), at most 4096 (gRPC
/// frames messages of under 4 GiB).
pub fn parse_message_mib(text: &str) -> Result<usize, String> {
    match text.parse::<usize>() {
        Ok(mib @ 1..=4096) => Ok(mib),
        _ => Err(format!("'{text}' is not a size in MiB from 1 to 4096")),
    }
}

/// A server address for a client flag (`--learner`, `--addr`): `http://host:port`, or
/// `https://host:port` for a server that serves TLS (with the client's `--tls-ca`).
pub fn parse_url(text: &str) -> Result<String, String> {
    let uri: tonic::transport::Uri = text
        .parse()
        .map_err(|e| format!("'{text}' is not a URL ({e}); write http://host:port"))?;
    // The authority's text after its last ':' (none for a bracketed IPv6 address alone).
    let port_text = uri
        .authority()
        .and_then(|a| a.as_str().rsplit_once(':'))
        .map(|(_, port)| port)
        .filter(|port| !port.contains(']'));
    match uri.scheme_str() {
        Some(scheme @ ("http" | "https"))
            if !matches!(uri.path(), "" | "/") || uri.query().is_some() =>
        {
            Err(format!(
                "'{text}': a server address has no path or query; write {scheme}://host:port"
            ))
        }
        Some("http" | "https")
            if uri.host().is_some_and(|h| !h.is_empty())
                && uri.port_u16().is_some_and(|p| p > 0) =>
        {
            Ok(text.to_owned())
        }
        Some("http" | "https") if port_text.is_some_and(|p| !p.is_empty()) => Err(format!(
            "'{text}': port '{}' is not a number from 1 to 65535",
            port_text.unwrap_or_default()
        )),
        Some(scheme @ ("http" | "https")) => Err(format!(
            "'{text}' needs a host and a port: {scheme}://host:port"
        )),
        Some(other) => Err(format!("'{text}': scheme '{other}' is not http or https")),
        None => Err(format!("'{text}' has no scheme; write http://{text}")),
    }
}

/// An address to listen on (`--listen`, `--metrics-listen`): `IP:PORT`, or `HOST:PORT` with
/// a name this machine resolves (`localhost:0`), taking its first address.
pub fn parse_listen(text: &str) -> Result<std::net::SocketAddr, String> {
    use std::net::ToSocketAddrs as _;
    if let Ok(addr) = text.parse() {
        return Ok(addr);
    }
    let Some((host, port)) = text.rsplit_once(':') else {
        return Err(format!(
            "'{text}' has no port: write HOST:PORT, e.g. 127.0.0.1:50051"
        ));
    };
    if host.contains(':') {
        return Err(format!(
            "'{text}': write an IPv6 address in brackets, [ADDRESS]:PORT"
        ));
    }
    let port: u16 = port
        .parse()
        .map_err(|_| format!("'{text}': port '{port}' is not a number from 0 to 65535"))?;
    (host, port)
        .to_socket_addrs()
        .ok()
        .and_then(|mut found| found.next())
        .ok_or_else(|| {
            format!("'{text}': '{host}' is no address of this machine and no name it resolves")
        })
}

/// The warning a server owes its operator when it listens where other hosts reach it with no
/// token: anyone who can connect may then call it (upload segments, query the policy).
pub fn unguarded(service: &str, addr: std::net::SocketAddr, token: Option<&str>) -> Option<String> {
    (token.is_none() && !addr.ip().is_loopback()).then(|| {
        format!(
            "the {service} listens on {addr} without a token: any host that reaches it may call \
             it; set --token-file or PTN_TOKEN"
        )
    })
}

/// A token's most bytes, and its file's: a secret is a line (a larger file is the wrong file),
/// and HTTP/2 servers refuse headers much longer than that.
const MAX_TOKEN_BYTES: u64 = 4096;

/// Reads the shared secret from a file or `PTN_TOKEN` (white space around it trimmed; an
/// empty `PTN_TOKEN` is none). A token is printable ASCII: one with a newline or a letter
/// beyond ASCII cannot travel in the HTTP header, and a server that came up with it would
/// refuse every call (its own local actors' too) instead of failing at start.
pub fn load_token(file: Option<&std::path::Path>) -> Result<Option<String>, String> {
    let (text, source) = match file {
        Some(path) => (
            ptn_process::read_small_file(path, MAX_TOKEN_BYTES)
                .map_err(|e| format!("token file: {e}"))?,
            format!("token file {}", path.display()),
        ),
        None => match std::env::var("PTN_TOKEN") {
            // Most often a secret that did not arrive (`PTN_TOKEN=$(cat missing)`): serving
            // without a token then would be the quiet way to fail.
            Ok(text) if text.is_empty() => {
                return Err(
                    "PTN_TOKEN is set but empty; unset it to run without a token".to_owned(),
                );
            }
            Ok(text) => (text, "PTN_TOKEN".to_owned()),
            Err(std::env::VarError::NotPresent) => return Ok(None),
            Err(std::env::VarError::NotUnicode(_)) => {
                return Err("PTN_TOKEN is not valid UTF-8".to_owned());
            }
        },
    };
    let token = text.trim();
    if token.is_empty() {
        return Err(format!("{source} holds no token (nothing but white space)"));
    }
    if token.len() as u64 > MAX_TOKEN_BYTES {
        return Err(format!(
            "{source}: the token is {} bytes, more than {MAX_TOKEN_BYTES}",
            token.len()
        ));
    }
    if let Some((at, c)) = token
        .chars()
        .enumerate()
        .find(|(_, c)| !(' '..='~').contains(c))
    {
        return Err(format!(
            "{source}: the token's character {} is {c:?}; a token is printable ASCII",
            at + 1
        ));
    }
    Ok(Some(token.to_owned()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn listen_addresses_take_names_and_say_what_is_wrong() {
        assert_eq!(parse_listen("0.0.0.0:50051").unwrap().port(), 50051);
        assert_eq!(parse_listen("[::1]:7").unwrap().to_string(), "[::1]:7");
        assert!(parse_listen("localhost:0").unwrap().ip().is_loopback());
        for (text, says) in [
            ("50051", "has no port: write HOST:PORT"),
            (
                "127.0.0.1:99999",
                "port '99999' is not a number from 0 to 65535",
            ),
            ("::1:50051", "in brackets"),
        ] {
            let err = parse_listen(text).unwrap_err();
            assert!(err.contains(says), "{text}: {err}");
        }
    }

    #[test]
    fn server_urls_say_what_is_wrong() {
        for ok in [
            "http://127.0.0.1:50052",
            "http://learner:50051/",
            "https://[::1]:7",
        ] {
            assert_eq!(parse_url(ok).as_deref(), Ok(ok));
        }
        for (text, says) in [
            (
                "http://127.0.0.1:99999",
                "port '99999' is not a number from 1 to 65535",
            ),
            (
                "http://127.0.0.1:0",
                "port '0' is not a number from 1 to 65535",
            ),
            ("http://127.0.0.1", "needs a host and a port"),
            ("http://[::1]", "needs a host and a port"),
            ("http://127.0.0.1:5/some/path", "has no path or query"),
            ("http://127.0.0.1:5?a=1", "has no path or query"),
            ("grpc://127.0.0.1:5", "scheme 'grpc' is not http or https"),
        ] {
            let err = parse_url(text).unwrap_err();
            assert!(err.contains(says), "{text}: {err}");
        }
    }

    #[test]
    fn a_segment_takes_its_least_bytes_and_little_more() {
        let (task, steps, envs) = (TaskId::Hopper, 64, 3);
        let (obs, act, n) = (task.obs_dim(), task.act_dim(), steps * envs);
        let stats = |dim: usize| RunningMeanStd {
            mean: vec![0.5; dim],
            var: vec![2.0; dim],
            count: n as f64,
        };
        let segment = Segment {
            weights_version: 1,
            num_envs: envs,
            steps,
            obs_dim: obs,
            act_dim: act,
            obs: vec![0.5; n * obs].into(),
            actions: vec![0.1; n * act].into(),
            log_probs: vec![-1.0; n].into(),
            rewards: vec![1.0; n].into(),
            terminated: vec![false; n],
            truncated: vec![false; n],
            truncated_obs: vec![],
            last_obs: vec![0.5; envs * obs].into(),
            obs_stats: stats(obs),
            return_stats: stats(1),
            episodes: vec![],
        };
        let encoded =
            prost::Message::encoded_len(&encode_segment(&segment, "a", task, Tag::default()))
                as u64;
        let least = least_segment_bytes(task, steps, envs);
        assert!(
            least <= encoded && encoded < least + least / 20 + 1024,
            "{encoded} bytes encoded, {least} at least"
        );
    }

    #[test]
    fn a_segment_survives_the_wire_unchanged() {
        let segment = Segment {
            weights_version: 3,
            num_envs: 2,
            steps: 2,
            obs_dim: 1,
            act_dim: 1,
            obs: vec![0.5, -0.25, 1.0, 2.0].into(),
            actions: vec![0.1, 0.2, 0.3, 0.4].into(),
            log_probs: vec![-1.0, -2.0, -3.0, -4.0].into(),
            rewards: vec![1.0, 0.0, 1.0, 1.0].into(),
            terminated: vec![false, true, false, false],
            truncated: vec![false, false, false, true],
            truncated_obs: vec![(3, vec![9.0])],
            last_obs: vec![7.0, 8.0].into(),
            obs_stats: RunningMeanStd {
                mean: vec![0.123456789012345],
                var: vec![2.5],
                count: 4.0,
            },
            return_stats: RunningMeanStd {
                mean: vec![1.0],
                var: vec![0.5],
                count: 4.0,
            },
            episodes: vec![(
                0,
                Episode {
                    env: 1,
                    total_reward: 1.5,
                    length: 7,
                    truncated: false,
                },
            )],
        };
        let expect = Expect {
            task: TaskId::InvertedPendulum,
            obs_dim: 1,
            act_dim: 1,
            steps: 2,
            max_envs: 8,
            newest_version: 3,
        };
        let back = decode_segment(
            &encode_segment(&segment, "a", TaskId::InvertedPendulum, Tag::default()),
            &expect,
        )
        .unwrap();
        assert_eq!(back.obs, segment.obs);
        assert_eq!(
            (back.terminated, back.truncated),
            (segment.terminated.clone(), segment.truncated.clone())
        );
        assert_eq!(back.truncated_obs, segment.truncated_obs);
        assert_eq!(
            back.obs_stats, segment.obs_stats,
            "statistics keep full precision"
        );
        assert_eq!(back.episodes, segment.episodes);

        // Without truncated samples, their empty matrix may be left out.
        let mut untruncated = segment.clone();
        untruncated.truncated = vec![false; 4];
        untruncated.truncated_obs.clear();
        let mut message =
            encode_segment(&untruncated, "a", TaskId::InvertedPendulum, Tag::default());
        message.truncated_obs = None;
        let back = decode_segment(&message, &expect).unwrap();
        assert!(back.truncated_obs.is_empty());

        // A truncation listed twice is refused.
        let mut message = encode_segment(&segment, "a", TaskId::InvertedPendulum, Tag::default());
        message.truncated_samples = vec![3, 3];
        message.truncated_obs = Some(pb::Matrix::from_f32(2, 1, &[9.0, 9.0]));
        let err = decode_segment(&message, &expect).unwrap_err();
        assert!(
            err.contains("truncated_samples[1] = 3 does not follow 3"),
            "{err}"
        );

        // An episode record that lies about its length or its end is refused.
        let lying = |edit: fn(&mut pb::FinishedEpisode)| {
            let mut message =
                encode_segment(&segment, "a", TaskId::InvertedPendulum, Tag::default());
            edit(&mut message.episodes[0]);
            decode_segment(&message, &expect).unwrap_err()
        };
        let err = lying(|e| e.length = 1001);
        assert!(err.contains("episodes[0].length is 1001"), "{err}");
        let err = lying(|e| e.env = 0);
        assert!(
            err.contains("where the segment's flags end no episode"),
            "{err}"
        );
        let err = lying(|e| e.truncated = true);
        assert!(err.contains("episodes[0].truncated is true"), "{err}");
        let mut twice = encode_segment(&segment, "a", TaskId::InvertedPendulum, Tag::default());
        twice.episodes.push(twice.episodes[0]);
        let err = decode_segment(&twice, &expect).unwrap_err();
        assert!(
            err.contains("episodes[1] does not come after episodes[0]"),
            "{err}"
        );
        // An episode that terminates on its last allowed step carries both flags, and its
        // record says it terminated: an honest actor's segment, accepted.
        let mut both = segment.clone();
        both.truncated[1] = true;
        let message = encode_segment(&both, "a", TaskId::InvertedPendulum, Tag::default());
        assert_eq!(
            decode_segment(&message, &expect).unwrap().episodes,
            both.episodes
        );
    }

    #[test]
    fn actor_ids_that_hide_or_forge_log_lines_are_refused() {
        assert!(check_actor_id("host-1/actor-0").is_ok());
        assert!(
            check_actor_id("")
                .unwrap_err()
                .contains("actor_id is empty")
        );
        assert!(
            check_actor_id("a\nINFO forged")
                .unwrap_err()
                .contains("control character")
        );
        let long = "a".repeat(MAX_ACTOR_ID_BYTES + 1);
        assert!(check_actor_id(&long).unwrap_err().contains("at most 128"));
    }

    #[test]
    fn a_token_no_client_could_send_is_refused_where_it_is_read() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("token");
        let read = |text: &str| {
            std::fs::write(&file, text).unwrap();
            load_token(Some(&file))
        };
        assert_eq!(read("  s3cret\n").unwrap().as_deref(), Some("s3cret"));
        assert_eq!(read("two words").unwrap().as_deref(), Some("two words"));
        for (text, needle) in [
            ("abc\ndef\n", "character 4 is '\\n'"),
            ("tab\there", "character 4 is '\\t'"),
            ("clé", "character 3 is 'é'"),
            (" \n\t", "holds no token (nothing but white space)"),
            ("", "holds no token"),
            (&"k".repeat(5000), "is longer than 4096 bytes"),
        ] {
            let err = read(text).unwrap_err();
            assert!(
                err.contains(needle) && err.contains("token file"),
                "{text:?}: {err}"
            );
        }
    }

    #[test]
    fn a_token_file_that_is_no_regular_file_is_refused_before_it_is_read() {
        let dir = tempfile::tempdir().unwrap();
        let err = load_token(Some(std::path::Path::new("/dev/zero"))).unwrap_err();
        assert_eq!(err, "token file: /dev/zero is not a regular file");
        let err = load_token(Some(dir.path())).unwrap_err();
        assert!(err.ends_with("is a folder, not a file"), "{err}");
    }

    #[test]
    fn a_server_open_to_other_hosts_without_a_token_is_warned_of() {
        let open = "0.0.0.0:50051".parse().unwrap();
        let warning = unguarded("learner", open, None).unwrap();
        assert!(warning.contains("learner listens on 0.0.0.0:50051 without a token"));
        assert_eq!(unguarded("learner", open, Some("k")), None);
        for local in ["127.0.0.1:50051", "[::1]:50051"] {
            assert_eq!(unguarded("learner", local.parse().unwrap(), None), None);
        }
    }

    #[test]
    fn tokens_are_checked() {
        let check = TokenCheck::new(Some("k".into()));
        let mut ok = tonic::Request::new(());
        ok.metadata_mut()
            .insert("authorization", "Bearer k".parse().unwrap());
        assert!(check.check(ok).is_ok());
        assert_eq!(
            check.check(tonic::Request::new(())).unwrap_err().code(),
            tonic::Code::Unauthenticated
        );
        assert!(TokenCheck::new(None).check(tonic::Request::new(())).is_ok());
        let with = |value: &str| {
            let mut request = tonic::Request::new(());
            request
                .metadata_mut()
                .insert("authorization", value.parse().unwrap());
            check.check(request).map(|_| ()).map_err(|s| s.code())
        };
        // The scheme's name is case-insensitive (RFC 6750); the token is not.
        for accepted in ["bearer k", "BEARER k", "Bearer   k"] {
            assert_eq!(with(accepted), Ok(()), "{accepted}");
        }
        for refused in ["Bearer K", "Basic k", "Bearerk", "k", "Bearer "] {
            assert_eq!(
                with(refused),
                Err(tonic::Code::Unauthenticated),
                "{refused}"
            );
        }
        // What is wrong is said: no header, another scheme, another token.
        let said = |request| check.check(request).unwrap_err().message().to_owned();
        assert!(said(tonic::Request::new(())).starts_with("missing authorization"));
        let mut basic = tonic::Request::new(());
        basic
            .metadata_mut()
            .insert("authorization", "Basic k".parse().unwrap());
        assert!(said(basic).contains("not of the form Bearer <token>"));
    }
}
