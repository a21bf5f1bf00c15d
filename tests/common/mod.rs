//! Helpers shared by the tests in this folder (each test binary uses some of them).
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output};
use std::sync::OnceLock;

/// Sends `signal` (`TERM`, `KILL`, …) to the process `pid`, as `kill -SIGNAL` does.
pub fn send_signal(pid: u32, signal: &str) {
    let sent = Command::new("kill")
        .arg(format!("-{signal}"))
        .arg(pid.to_string())
        .status()
        .unwrap();
    assert!(sent.success(), "kill -{signal} {pid}: {sent}");
}

/// A child process killed on drop.
pub struct Proc(pub Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// The interpreter of the tests' Python environment (Gymnasium, safetensors); the set-up
/// (`tests/python/setup.sh`) runs once per test binary and fails the test loudly if it cannot.
pub fn python() -> &'static Path {
    static PYTHON: OnceLock<PathBuf> = OnceLock::new();
    PYTHON.get_or_init(|| {
        let setup = repo_root().join("tests/python/setup.sh");
        let output = Command::new("bash")
            .arg(&setup)
            .output()
            .unwrap_or_else(|err| {
                panic!(
                    "this test needs the tests' Python environment: could not run {}: {err}",
                    setup.display()
                )
            });
        assert!(
            output.status.success(),
            "this test needs the tests' Python environment; {} failed:\n{}",
            setup.display(),
            String::from_utf8_lossy(&output.stderr)
        );
        PathBuf::from(String::from_utf8(output.stdout).unwrap().trim())
    })
}

/// `python <script>` in the tests' environment with the project's package (`python/`)
/// importable, as `pip install -e python` would make it.
pub fn python_script(script: &str) -> Command {
    let mut command = Command::new(python());
    command
        .arg(repo_root().join(script))
        .env("PYTHONPATH", repo_root().join("python"));
    command
}

/// Runs `command` to its end and returns its output; fails the test, with the command and its
/// stderr, unless it succeeded.
pub fn succeed(command: &mut Command) -> Output {
    let output = command
        .output()
        .unwrap_or_else(|err| panic!("could not run {command:?}: {err}"));
    assert!(
        output.status.success(),
        "{command:?} failed ({}):\n{}",
        output.status,
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

/// Waits up to `seconds` for `child` to exit and returns its status; fails, with `context()`
/// (the logs that explain it), if it is still running then.
pub fn exit_within(child: &mut Child, seconds: u64, context: impl Fn() -> String) -> ExitStatus {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(seconds);
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "still running {seconds} s on: {}",
            context()
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}

/// A count of a distributed learner's closing log line ("segments received over the run
/// accepted=… dropped_stale=… rejected=… replayed=… lost=…") in `log`.
pub fn closing_count(log: &str, name: &str) -> u64 {
    let line = log
        .lines()
        .rfind(|l| l.contains("segments received over the run"))
        .unwrap_or_else(|| panic!("the learner logged no closing line:\n{log}"));
    let at = line
        .find(&format!("{name}="))
        .unwrap_or_else(|| panic!("no {name} in: {line}"))
        + name.len()
        + 1;
    line[at..]
        .chars()
        .take_while(char::is_ascii_digit)
        .collect::<String>()
        .parse()
        .unwrap_or_else(|_| panic!("{name} is no count in: {line}"))
}

/// Runs `command` to its end and returns its stderr; fails the test, with the command and its
/// stderr, unless it failed saying `needle`.
pub fn fail_saying(command: &mut Command, needle: &str) -> String {
    let output = command
        .output()
        .unwrap_or_else(|err| panic!("could not run {command:?}: {err}"));
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    assert!(
        !output.status.success() && stderr.contains(needle),
        "{command:?} should have failed saying {needle:?}; it exited {}:\n{stderr}",
        output.status
    );
    stderr
}

/// Sends `frames` as they are, as the request messages of `method` (`/ptn.v1.Learner/…`):
/// what a peer that speaks gRPC but not this protocol's messages, or lies in them, sends.
pub async fn send_raw_frames(
    channel: tonic::transport::Channel,
    method: &'static str,
    frames: Vec<Vec<u8>>,
) -> Result<(), tonic::Status> {
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready()
        .await
        .map_err(|e| tonic::Status::unavailable(e.to_string()))?;
    let path = tonic::codegen::http::uri::PathAndQuery::from_static(method);
    let request = tonic::Request::new(tokio_stream::iter(frames));
    grpc.client_streaming(request, path, RawCodec)
        .await
        .map(drop)
}

/// Frames of bytes both ways, untouched.
#[derive(Clone, Copy)]
struct RawCodec;

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawCodec;
    type Decoder = RawCodec;

    fn encoder(&mut self) -> RawCodec {
        RawCodec
    }

    fn decoder(&mut self) -> RawCodec {
        RawCodec
    }
}

impl tonic::codec::Encoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;

    fn encode(
        &mut self,
        item: Vec<u8>,
        buf: &mut tonic::codec::EncodeBuf<'_>,
    ) -> Result<(), tonic::Status> {
        use prost::bytes::BufMut;
        buf.put_slice(&item);
        Ok(())
    }
}

impl tonic::codec::Decoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;

    fn decode(
        &mut self,
        buf: &mut tonic::codec::DecodeBuf<'_>,
    ) -> Result<Option<Vec<u8>>, tonic::Status> {
        use prost::bytes::Buf;
        Ok(Some(buf.copy_to_bytes(buf.remaining()).to_vec()))
    }
}

/// Posts `body` as it is, gRPC's 5-byte message prefixes included, as the request of
/// `method` on the plain-text server at `addr`; returns the call's status. For framing
/// tonic's client never sends, such as a bad compression flag.
pub async fn post_raw_body(
    addr: std::net::SocketAddr,
    method: &str,
    body: Vec<u8>,
) -> tonic::Status {
    let tcp = tokio::net::TcpStream::connect(addr).await.expect("connect");
    let (client, connection) = h2::client::handshake(tcp).await.expect("HTTP/2 handshake");
    tokio::spawn(connection);
    let mut client = client.ready().await.expect("HTTP/2 ready");
    let request = http::Request::post(format!("http://{addr}{method}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(())
        .expect("a request");
    let (response, mut sending) = client.send_request(request, false).expect("send");
    sending
        .send_data(bytes::Bytes::from(body), true)
        .expect("send the body");
    let (head, mut answer) = response.await.expect("a response").into_parts();
    // A refusal before any reply comes as headers only; otherwise in the trailers.
    if let Some(status) = tonic::Status::from_header_map(&head.headers) {
        return status;
    }
    while let Some(data) = answer.data().await {
        let data = data.expect("the reply's data");
        let _ = answer.flow_control().release_capacity(data.len());
    }
    let trailers = answer
        .trailers()
        .await
        .expect("trailers")
        .expect("the reply ends with trailers");
    tonic::Status::from_header_map(&trailers).expect("a grpc-status in the trailers")
}
