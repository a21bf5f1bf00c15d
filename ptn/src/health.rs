//! `ptn health`: asks a server's gRPC health service whether it is serving (the containers'
//! health check); exit status 0 only when it is.

use ptn_process::out;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Parser;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

#[derive(Parser)]
pub struct Args {
    /// The server, e.g. http://127.0.0.1:50051.
    #[arg(long, default_value = "http://127.0.0.1:50051", value_parser = ptn_transport::parse_url)]
    addr: String,
    /// A service name (e.g. ptn.v1.Evaluator); the server as a whole when left out.
    #[arg(long, default_value = "")]
    service: String,
    /// Give up after this many milliseconds.
    #[arg(long, default_value_t = 3000, value_parser = clap::value_parser!(u64).range(1..))]
    timeout_ms: u64,
    #[command(flatten)]
    tls: ptn_transport::tls::ClientTls,
}

pub fn run(args: Args) -> Result<()> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let status = runtime.block_on(async {
        tokio::time::timeout(Duration::from_millis(args.timeout_ms), async {
            let channel = args
                .tls
                .endpoint(&args.addr, false)
                .map_err(anyhow::Error::msg)?
                .connect()
                .await
                .with_context(|| format!("connecting to {}", args.addr))?;
            let mut client = HealthClient::new(channel);
            let reply = client
                .check(HealthCheckRequest {
                    service: args.service.clone(),
                })
                .await
                .with_context(|| format!("health check of {}", args.addr))?;
            anyhow::Ok(reply.into_inner().status())
        })
        .await
        .with_context(|| format!("{} did not answer in {} ms", args.addr, args.timeout_ms))?
    })?;
    if status != ServingStatus::Serving {
        bail!("{} is {}", args.addr, status.as_str_name());
    }
    out!("{} SERVING", args.addr)?;
    Ok(())
}
