//! TLS on every link (rustls through tonic): the flags servers and clients share, the
//! configurations made from them, and the rule that a token never crosses a network in clear
//! text unless the user says `--insecure`.

use std::net::IpAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity, ServerTlsConfig};

/// How often either end of a connection pings the other, and how long it waits for the
/// answer before it calls the connection dead (HTTP/2 keepalive).
pub const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(5);
pub const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(5);

/// Calls one connection may have open at once: an actor holds three, a client pipelining
/// queries a few dozen. Past this the client's HTTP/2 queues its calls; without it tonic sets
/// no bound, and one connection could open streams until the server runs out of memory.
pub const MAX_STREAMS_PER_CONNECTION: u32 = 256;

/// A server's TLS flags.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct ServerTls {
    /// PEM certificate (chain) this server presents; with --tls-key, it serves TLS only.
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA certificate: clients must present a certificate it signed (mutual TLS).
    #[arg(long, requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
}

/// A client's TLS flags, for `https://` addresses.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct ClientTls {
    /// PEM CA certificate that signed the server's certificate (else the server must be
    /// reached over http://).
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    /// PEM certificate this client presents to servers that require mutual TLS.
    #[arg(long, requires = "tls_client_key")]
    pub tls_client_cert: Option<PathBuf>,
    /// PEM private key of --tls-client-cert.
    #[arg(long, requires = "tls_client_cert")]
    pub tls_client_key: Option<PathBuf>,
    /// The name the server's certificate must carry (default: the address's host).
    #[arg(long)]
    pub tls_domain: Option<String>,
    /// Send the token over plain http:// to an address that is not loopback.
    #[arg(long)]
    pub insecure: bool,
}

impl ClientTls {
    /// The first of these flags given, for a command that has no client link to use them on.
    pub fn first_given(&self) -> Option<&'static str> {
        self.given().next()
    }

    /// These flags that were given, in order.
    fn given(&self) -> impl Iterator<Item = &'static str> {
        [
            ("--tls-ca", self.tls_ca.is_some()),
            ("--tls-client-cert", self.tls_client_cert.is_some()),
            ("--tls-client-key", self.tls_client_key.is_some()),
            ("--tls-domain", self.tls_domain.is_some()),
            ("--insecure", self.insecure),
        ]
        .into_iter()
        .filter_map(|(flag, given)| given.then_some(flag))
    }
}

/// What a PEM file given to a TLS flag must hold.
#[derive(Clone, Copy)]
enum Pem {
    Certificate,
    PrivateKey,
}

/// The PEM file `path` of the flag `what`, checked to hold `holds`: a key given for a
/// certificate would otherwise surface as rustls's "peer sent no certificates", at the
/// server's start, with no peer involved.
fn read(path: &Path, what: &str, holds: Pem) -> Result<Vec<u8>, String> {
    let text =
        ptn_process::read_small_file(path, MAX_PEM_BYTES).map_err(|e| format!("{what} {e}"))?;
    if !text.contains("-----BEGIN ") {
        return Err(format!("{what} {} is not a PEM file", path.display()));
    }
    let (found, wanted) = match holds {
        // "PRIVATE KEY", "RSA PRIVATE KEY", "EC PRIVATE KEY".
        Pem::PrivateKey => (text.contains(" PRIVATE KEY-----"), "private key"),
        Pem::Certificate => (text.contains("-----BEGIN CERTIFICATE-----"), "certificate"),
    };
    if !found {
        return Err(format!(
            "{what} {} holds no {wanted} (a PEM file of another kind)",
            path.display()
        ));
    }
    Ok(text.into_bytes())
}

/// A TLS configuration that tonic refused, with the causes behind its "transport error"
/// (rustls's reason), naming the flags where the reason is a key of another certificate.
fn tls_error(error: &dyn std::error::Error, cert_flag: &str, key_flag: &str) -> String {
    let mut text = error.to_string();
    let mut cause = error.source();
    while let Some(inner) = cause {
        text += &format!(": {inner}");
        cause = inner.source();
    }
    if text.contains("KeyMismatch") {
        return format!("{key_flag} is not the private key of {cert_flag}'s certificate ({text})");
    }
    format!("TLS configuration: {text}")
}

/// The largest certificate, key or CA bundle read (a system's whole CA bundle is a few
/// hundred kB): a device or a wrong file gets an error, not all of memory.
const MAX_PEM_BYTES: u64 = 1 << 20;

impl ServerTls {
    /// The server's TLS configuration, or `None` to serve plain HTTP/2.
    pub fn config(&self) -> Result<Option<ServerTlsConfig>, String> {
        let (Some(cert), Some(key)) = (&self.tls_cert, &self.tls_key) else {
            return Ok(None);
        };
        let identity = Identity::from_pem(
            read(cert, "--tls-cert", Pem::Certificate)?,
            read(key, "--tls-key", Pem::PrivateKey)?,
        );
        let mut config = ServerTlsConfig::new().identity(identity);
        if let Some(ca) = &self.tls_client_ca {
            config = config.client_ca_root(Certificate::from_pem(read(
                ca,
                "--tls-client-ca",
                Pem::Certificate,
            )?));
        }
        Ok(Some(config))
    }

    /// A server builder with keepalive, serving TLS when configured.
    pub fn server(&self) -> Result<tonic::transport::Server, String> {
        let builder = tonic::transport::Server::builder()
            .http2_keepalive_interval(Some(KEEPALIVE_INTERVAL))
            .http2_keepalive_timeout(Some(KEEPALIVE_TIMEOUT))
            .max_concurrent_streams(Some(MAX_STREAMS_PER_CONNECTION));
        match self.config()? {
            Some(config) => builder
                .tls_config(config)
                .map_err(|e| tls_error(&e, "--tls-cert", "--tls-key")),
            None => Ok(builder),
        }
    }
}

/// Whether `host` (of a URL) names this machine.
fn is_loopback(host: &str) -> bool {
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host.eq_ignore_ascii_case("localhost")
        || host.parse::<IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

impl ClientTls {
    /// An endpoint for `url` (already checked by [`crate::parse_url`]) with keepalive and,
    /// for `https://`, TLS. Refuses to send `with_token` in clear text off this machine
    /// unless `--insecure`, and an `https://` address without `--tls-ca`.
    pub fn endpoint(&self, url: &str, with_token: bool) -> Result<Endpoint, String> {
        let uri: tonic::transport::Uri = url.parse().map_err(|e| format!("'{url}': {e}"))?;
        let host = uri.host().unwrap_or_default().to_owned();
        let endpoint = Endpoint::from_shared(url.to_owned())
            .map_err(|e| format!("'{url}': {e}"))?
            .tcp_nodelay(true)
            .http2_keep_alive_interval(KEEPALIVE_INTERVAL)
            .keep_alive_timeout(KEEPALIVE_TIMEOUT)
            .keep_alive_while_idle(true)
            .connect_timeout(Duration::from_secs(10));
        if uri.scheme_str() != Some("https") {
            if with_token && !self.insecure && !is_loopback(&host) {
                return Err(format!(
                    "refusing to send the token in clear text to {host}: use https:// with \
                     --tls-ca, or say --insecure on a network you trust"
                ));
            }
            // Every TLS flag but --insecure (which only allows clear text).
            if let Some(flag) = self.given().find(|flag| *flag != "--insecure") {
                return Err(format!(
                    "'{url}' is plain http:// but TLS flags were given ({flag}); write https://"
                ));
            }
            return Ok(endpoint);
        }
        let ca = self.tls_ca.as_ref().ok_or_else(|| {
            format!(
                "'{url}' is https://: give --tls-ca, the CA certificate that signed the server's"
            )
        })?;
        let mut config = ClientTlsConfig::new()
            .ca_certificate(Certificate::from_pem(read(
                ca,
                "--tls-ca",
                Pem::Certificate,
            )?))
            .domain_name(self.tls_domain.clone().unwrap_or(host));
        if let (Some(cert), Some(key)) = (&self.tls_client_cert, &self.tls_client_key) {
            config = config.identity(Identity::from_pem(
                read(cert, "--tls-client-cert", Pem::Certificate)?,
                read(key, "--tls-client-key", Pem::PrivateKey)?,
            ));
        }
        endpoint
            .tls_config(config)
            .map_err(|e| tls_error(&e, "--tls-client-cert", "--tls-client-key"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_token_stays_off_plain_links_that_leave_the_machine() {
        let plain = ClientTls::default();
        for url in ["http://127.0.0.1:1", "http://localhost:1", "http://[::1]:1"] {
            assert!(plain.endpoint(url, true).is_ok(), "{url}");
        }
        let err = plain.endpoint("http://10.1.2.3:50051", true).unwrap_err();
        assert!(
            err.contains("clear text to 10.1.2.3") && err.contains("--insecure"),
            "{err}"
        );
        assert!(
            plain.endpoint("http://10.1.2.3:50051", false).is_ok(),
            "no token, no secret"
        );
        let insecure = ClientTls {
            insecure: true,
            ..ClientTls::default()
        };
        assert!(insecure.endpoint("http://10.1.2.3:50051", true).is_ok());
        let err = plain.endpoint("https://10.1.2.3:50051", true).unwrap_err();
        assert!(err.contains("--tls-ca"), "{err}");
        // A TLS flag on a plain link would do nothing: refused, naming the flag.
        let domain = ClientTls {
            tls_domain: Some("learner".into()),
            ..ClientTls::default()
        };
        let err = domain.endpoint("http://127.0.0.1:1", false).unwrap_err();
        assert!(
            err.contains("is plain http:// but TLS flags were given (--tls-domain)"),
            "{err}"
        );
    }

    #[test]
    fn certificate_flags_that_are_not_pem_files_are_named() {
        let dir = std::env::temp_dir().join(format!("ptn-tls-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let junk = dir.join("junk.pem");
        std::fs::write(&junk, "not a certificate").unwrap();
        let server = ServerTls {
            tls_cert: Some(junk.clone()),
            tls_key: Some(dir.join("missing.pem")),
            tls_client_ca: None,
        };
        let err = server.config().unwrap_err();
        assert!(
            err.contains("--tls-cert") && err.contains("not a PEM file"),
            "{err}"
        );
        // A PEM file of the other kind: a key for the certificate, a certificate for the key.
        let (key, cert) = (dir.join("key.pem"), dir.join("cert.pem"));
        std::fs::write(
            &key,
            "-----BEGIN PRIVATE KEY-----\nAA==\n-----END PRIVATE KEY-----\n",
        )
        .unwrap();
        std::fs::write(
            &cert,
            "-----BEGIN CERTIFICATE-----\nAA==\n-----END CERTIFICATE-----\n",
        )
        .unwrap();
        for (tls_cert, tls_key, says) in [(&key, &key, "--tls-cert"), (&cert, &cert, "--tls-key")] {
            let server = ServerTls {
                tls_cert: Some(tls_cert.clone()),
                tls_key: Some(tls_key.clone()),
                tls_client_ca: None,
            };
            let err = server.config().unwrap_err();
            assert!(
                err.contains(says) && err.contains("holds no"),
                "{says}: {err}"
            );
        }
        let client = ClientTls {
            tls_ca: Some(dir.join("missing.pem")),
            ..ClientTls::default()
        };
        let err = client.endpoint("https://h:1", false).unwrap_err();
        assert!(
            err.contains("--tls-ca") && err.contains("missing.pem"),
            "{err}"
        );
        // Neither a device that never ends nor a FIFO that never opens is read.
        let fifo = dir.join("fifo.pem");
        assert!(
            std::process::Command::new("mkfifo")
                .arg(&fifo)
                .status()
                .unwrap()
                .success()
        );
        for (path, says) in [
            ("/dev/zero", "/dev/zero is not a regular file"),
            (fifo.to_str().unwrap(), "fifo.pem is not a regular file"),
        ] {
            let client = ClientTls {
                tls_ca: Some(path.into()),
                ..ClientTls::default()
            };
            let err = client.endpoint("https://h:1", false).unwrap_err();
            assert!(err.contains("--tls-ca") && err.contains(says), "{err}");
        }
        let huge = dir.join("huge.pem");
        std::fs::write(&huge, vec![b'-'; (MAX_PEM_BYTES + 1) as usize]).unwrap();
        let server = ServerTls {
            tls_cert: Some(huge),
            tls_key: Some(junk.clone()),
            tls_client_ca: None,
        };
        let err = server.config().unwrap_err();
        assert!(
            err.contains("--tls-cert") && err.contains("is longer than 1048576 bytes"),
            "{err}"
        );
        std::fs::remove_dir_all(dir).unwrap();
    }
}
