//! `tap deploy`: what a deployment needs before its processes start.

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use std::path::PathBuf;
use tap_run::deploy_tls::{write_deployment, TlsDeployment};

/// Subcommands of `tap deploy`.
#[derive(Subcommand, Debug)]
pub enum DeployCommand {
    /// A CA, a certificate per process (mutual TLS) and the router's configuration that binds
    /// each actor's certificate to its own episode key.
    Tls(TlsArgs),
}

/// Arguments of `tap deploy tls`.
#[derive(Args, Debug)]
pub struct TlsArgs {
    /// Output folder (created; existing files of the same names are replaced).
    #[arg(long)]
    out: PathBuf,
    /// An actor id that gets a certificate bound to that id's episode key (repeat, or separate
    /// by commas).
    #[arg(
        long = "actor",
        value_delimiter = ',',
        required_unless_present = "actor_pool"
    )]
    actors: Vec<String>,
    /// Also one certificate (`actor-pool`) that many actors share and that may publish
    /// episodes under any id: for the replicas of a compose service.
    #[arg(long)]
    actor_pool: bool,
    /// Private keys readable by everyone inside an output folder only its owner may enter, for
    /// containers that run as another user and get the files bind-mounted (`ca.key` stays
    /// private).
    #[arg(long)]
    keys_readable: bool,
    /// A name or address the router is reached at (repeat; default: router, localhost,
    /// 127.0.0.1). Clients check the router's certificate against the endpoint's host.
    #[arg(long = "router-name", value_delimiter = ',')]
    router_names: Vec<String>,
    /// The folder as the router will see it, written into its configuration (default: the
    /// output folder; e.g. where a container mounts it).
    #[arg(long)]
    cert_dir_in_config: Option<PathBuf>,
    /// Days the certificates are valid.
    #[arg(long, default_value_t = 365)]
    days: u32,
}

pub fn run(cmd: DeployCommand) -> Result<()> {
    match cmd {
        DeployCommand::Tls(args) => tls(args),
    }
}

fn tls(args: TlsArgs) -> Result<()> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let out = args
        .out
        .canonicalize()
        .with_context(|| format!("{}", args.out.display()))?;
    let router_names = if args.router_names.is_empty() {
        ["router", "localhost", "127.0.0.1"]
            .map(String::from)
            .to_vec()
    } else {
        args.router_names
    };
    let deployment = TlsDeployment {
        actors: args.actors,
        actor_pool: args.actor_pool,
        router_names,
        cert_dir_in_config: args.cert_dir_in_config.unwrap_or_else(|| out.clone()),
        days: args.days,
        keys_readable: args.keys_readable,
    };
    let written = write_deployment(&out, &deployment)?;
    tracing::info!(
        files = written.len(),
        dir = %out.display(),
        "wrote the CA, the certificates and router-tls.json5; keep ca.key off the hosts"
    );
    Ok(())
}
