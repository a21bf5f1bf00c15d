//! Counters in the Prometheus text exposition format (version 0.0.4), served on
//! `GET /metrics` by a minimal HTTP/1.1 server: the services need nothing more of HTTP, and a
//! scraper or `curl` reads it.

use std::fmt::Write as _;
use std::sync::Arc;
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

/// One scrape's worth of samples, written in order with their HELP and TYPE lines.
#[derive(Default)]
pub struct Exposition {
    text: String,
}

impl Exposition {
    pub fn new() -> Exposition {
        Exposition::default()
    }

    /// A value that only grows (name it `…_total`).
    pub fn counter(&mut self, name: &str, help: &str, value: f64) -> &mut Exposition {
        self.sample(name, help, "counter", value)
    }

    /// A value that goes up and down.
    pub fn gauge(&mut self, name: &str, help: &str, value: f64) -> &mut Exposition {
        self.sample(name, help, "gauge", value)
    }

    fn sample(&mut self, name: &str, help: &str, kind: &str, value: f64) -> &mut Exposition {
        debug_assert!(
            name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'),
            "metric name {name}"
        );
        let help = help.replace('\\', "\\\\").replace('\n', "\\n");
        let value = if value.is_nan() {
            "NaN".to_owned()
        } else if value.is_infinite() {
            if value > 0.0 { "+Inf" } else { "-Inf" }.to_owned()
        } else {
            value.to_string()
        };
        let _ = write!(
            self.text,
            "# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {value}\n"
        );
        self
    }

    pub fn finish(&mut self) -> String {
        std::mem::take(&mut self.text)
    }
}

/// Serves `render()` on `GET /metrics` until the task is dropped. Each connection is answered
/// once and closed; a request that is malformed, too large or too slow gets an error status
/// (or is dropped) without affecting anything else.
pub async fn serve(listener: TcpListener, render: Arc<dyn Fn() -> String + Send + Sync>) {
    loop {
        let (stream, peer) = match listener.accept().await {
            Ok(accepted) => accepted,
            Err(err) => {
                tracing::warn!("metrics: accept failed: {err}");
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        let render = render.clone();
        tokio::spawn(async move {
            let answered = tokio::time::timeout(Duration::from_secs(5), answer(stream, &*render));
            if let Ok(Err(err)) | Err(err) = answered.await.map_err(std::io::Error::other) {
                tracing::debug!(%peer, "metrics request: {err}");
            }
        });
    }
}

async fn answer(
    mut stream: TcpStream,
    render: &(dyn Fn() -> String + Send + Sync),
) -> std::io::Result<()> {
    let mut request = Vec::with_capacity(512);
    let mut buf = [0u8; 1024];
    while !request.windows(4).any(|w| w == b"\r\n\r\n") {
        if request.len() > 8192 {
            return respond(
                &mut stream,
                "431 Request Header Fields Too Large",
                "text/plain",
                "request too large\n",
            )
            .await;
        }
        let n = stream.read(&mut buf).await?;
        if n == 0 {
            return Ok(());
        }
        request.extend_from_slice(&buf[..n]);
    }
    let line = String::from_utf8_lossy(&request);
    let mut parts = line.lines().next().unwrap_or("").split(' ');
    let (method, path) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let (status, body) = match (method, path.split('?').next().unwrap_or("")) {
        ("GET", "/metrics") => ("200 OK", render()),
        ("GET", _) => (
            "404 Not Found",
            "not found: the counters are at /metrics\n".to_owned(),
        ),
        _ => ("405 Method Not Allowed", "only GET is served\n".to_owned()),
    };
    respond(
        &mut stream,
        status,
        "text/plain; version=0.0.4; charset=utf-8",
        &body,
    )
    .await
}

async fn respond(
    stream: &mut TcpStream,
    status: &str,
    kind: &str,
    body: &str,
) -> std::io::Result<()> {
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {kind}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes()).await?;
    stream.write_all(body.as_bytes()).await?;
    stream.shutdown().await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_the_text_format() {
        let text = Exposition::new()
            .counter("ptn_steps_total", "Environment steps.", 4096.0)
            .gauge("ptn_sps", "Steps per second.", 2.5)
            .gauge("ptn_nan", "Not a number\nyet.", f64::NAN)
            .finish();
        assert_eq!(
            text,
            "# HELP ptn_steps_total Environment steps.\n# TYPE ptn_steps_total counter\nptn_steps_total 4096\n\
             # HELP ptn_sps Steps per second.\n# TYPE ptn_sps gauge\nptn_sps 2.5\n\
             # HELP ptn_nan Not a number\\nyet.\n# TYPE ptn_nan gauge\nptn_nan NaN\n"
        );
    }

    async fn get(addr: std::net::SocketAddr, request: &[u8]) -> String {
        let mut stream = TcpStream::connect(addr).await.unwrap();
        stream.write_all(request).await.unwrap();
        let mut reply = String::new();
        stream.read_to_string(&mut reply).await.unwrap();
        reply
    }

    #[tokio::test]
    async fn serves_metrics_and_refuses_everything_else() {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let calls = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let counted = calls.clone();
        let server = tokio::spawn(serve(
            listener,
            Arc::new(move || {
                let n = counted.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1;
                Exposition::new()
                    .counter("scrapes_total", "Scrapes.", n as f64)
                    .finish()
            }),
        ));
        let reply = get(addr, b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n").await;
        assert!(reply.starts_with("HTTP/1.1 200 OK\r\n"), "{reply}");
        assert!(reply.ends_with("scrapes_total 1\n"), "{reply}");
        let reply = get(addr, b"GET /other HTTP/1.1\r\n\r\n").await;
        assert!(reply.starts_with("HTTP/1.1 404"), "{reply}");
        let reply = get(addr, b"POST /metrics HTTP/1.1\r\n\r\n").await;
        assert!(reply.starts_with("HTTP/1.1 405"), "{reply}");
        let reply = get(addr, &[b'x'; 9000]).await;
        assert!(reply.starts_with("HTTP/1.1 431"), "{reply}");
        // The server survived all of that.
        let reply = get(addr, b"GET /metrics HTTP/1.0\r\n\r\n").await;
        assert!(reply.ends_with("scrapes_total 2\n"), "{reply}");
        server.abort();
    }
}
