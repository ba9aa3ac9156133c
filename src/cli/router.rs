//! `tap router`: a zenoh router and nothing else, for deployments whose processes should meet
//! at a rendezvous that outlives any of them.

use anyhow::Result;
use clap::Args;
use tap_proto::ZenohArgs;

/// Arguments of `tap router`.
#[derive(Args, Debug)]
pub struct RouterArgs {
    #[command(flatten)]
    zenoh: ZenohArgs,
}

pub async fn run(args: RouterArgs) -> Result<()> {
    let mut zenoh = args.zenoh;
    if zenoh.listen.is_empty() && zenoh.config_file.is_none() {
        zenoh.listen.push(tap_proto::net::DEFAULT_ENDPOINT.into());
    }
    let session = super::open_session(&zenoh, tap_proto::net::RENDEZVOUS_MODE, "router").await?;
    tracing::info!(listen = ?zenoh.listen, "zenoh router up");
    super::shutdown_signal().await;
    let _ = session.close().await;
    Ok(())
}
