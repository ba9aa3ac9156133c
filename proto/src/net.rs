//! zenoh session set-up shared by every `tap` subcommand.
//!
//! Topology: the replay server (or `tap router`) opens its session in *router* mode and listens;
//! every other process is a *client* that connects to it, so all traffic meets at one rendezvous
//! and an actor on another host needs one endpoint only. (Peers attached to a router do not get
//! each other's traffic routed without gossip; clients do, and they reconnect by themselves.) Multicast scouting (UDP) and gossip are
//! off unless asked for, so nothing is discovered or contacted behind the user's back; tests use
//! 127.0.0.1 only.

use clap::Args;
use std::path::PathBuf;

/// The mode of the rendezvous process (the replay server or `tap router`).
pub const RENDEZVOUS_MODE: &str = "router";
/// Where members connect and the rendezvous listens unless told otherwise.
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// The mode of every other process.
pub const MEMBER_MODE: &str = "client";

/// zenoh connection arguments, flattened into every subcommand that talks to the system.
#[derive(Args, Clone, Debug, Default)]
pub struct ZenohArgs {
    /// Endpoint(s) to connect to, e.g. `tcp/127.0.0.1:7447` (several: repeat the flag or
    /// separate them by commas).
    #[arg(
        long = "connect",
        value_name = "ENDPOINT",
        env = "TAP_CONNECT",
        value_delimiter = ','
    )]
    pub connect: Vec<String>,
    /// Endpoint(s) to listen on, e.g. `tcp/0.0.0.0:7447`.
    #[arg(long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// zenoh mode: peer, client or router (default: router for the replay, client otherwise).
    #[arg(long = "mode", value_name = "MODE")]
    pub mode: Option<String>,
    /// A zenoh configuration file (json5) to start from.
    #[arg(long = "zenoh-config", value_name = "FILE", env = "TAP_ZENOH_CONFIG")]
    pub config_file: Option<PathBuf>,
    /// Extra configuration as KEY:VALUE (VALUE in json5), e.g.
    /// `--cfg 'transport/link/tx/batch_size:8192'`; applied last.
    #[arg(long = "cfg", value_name = "KEY:VALUE")]
    pub cfg: Vec<String>,
    /// Enable multicast scouting (UDP, off by default).
    #[arg(long = "multicast-scouting")]
    pub multicast_scouting: bool,
    /// User name for zenoh's user/password authentication (the router's dictionary must know
    /// it; with access control on, the name selects what the process may publish and read).
    #[arg(
        long = "zenoh-user",
        value_name = "NAME",
        env = "TAP_ZENOH_USER",
        requires = "password_file"
    )]
    pub user: Option<String>,
    /// File whose first line is the password of `--zenoh-user` (a file, so the password stays
    /// out of process listings; docker secrets land as such files).
    #[arg(
        long = "zenoh-password-file",
        value_name = "FILE",
        env = "TAP_ZENOH_PASSWORD_FILE",
        requires = "user"
    )]
    pub password_file: Option<PathBuf>,
    /// The deployment's CA certificate (PEM): with `--tls-cert` and `--tls-key`, `tls/`
    /// endpoints use mutual TLS, each side proving itself with a certificate this CA signed
    /// (`tap deploy tls` makes them). The certificate's common name is the process's identity
    /// in the router's access rules.
    #[arg(
        long = "tls-ca",
        value_name = "FILE",
        env = "TAP_TLS_CA",
        requires_all = ["tls_cert", "tls_key"]
    )]
    pub tls_ca: Option<PathBuf>,
    /// This process's certificate (PEM), signed by `--tls-ca`.
    #[arg(
        long = "tls-cert",
        value_name = "FILE",
        env = "TAP_TLS_CERT",
        requires = "tls_ca"
    )]
    pub tls_cert: Option<PathBuf>,
    /// This process's private key (PEM).
    #[arg(
        long = "tls-key",
        value_name = "FILE",
        env = "TAP_TLS_KEY",
        requires = "tls_ca"
    )]
    pub tls_key: Option<PathBuf>,
}

/// Why a session could not be configured or opened.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    /// A configuration value was refused.
    #[error("zenoh configuration `{key}`: {message}")]
    Config {
        /// The configuration key.
        key: String,
        /// zenoh's message.
        message: String,
    },
    /// The password file could not be read.
    #[error("zenoh password file {path}: {message}")]
    Password {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// A TLS file is missing or unreadable.
    #[error("TLS file {path}: {message}")]
    TlsFile {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// Opening the session failed.
    #[error("cannot open the zenoh session: {0}")]
    Open(String),
}

fn insert(config: &mut zenoh::Config, key: &str, json5: &str) -> Result<(), NetError> {
    config
        .insert_json5(key, json5)
        .map_err(|e| NetError::Config {
            key: key.to_owned(),
            message: e.to_string(),
        })
}

fn json_list(items: &[String]) -> String {
    serde_json::to_string(items).unwrap_or_else(|_| "[]".into())
}

fn json_string(s: &str) -> String {
    serde_json::to_string(s).unwrap_or_else(|_| "\"\"".into())
}

/// The first line of a password file, trimmed; an empty password is refused, as zenoh would.
fn read_password(path: &std::path::Path) -> Result<String, NetError> {
    let err = |message: String| NetError::Password {
        path: path.display().to_string(),
        message,
    };
    let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
    let password = text.lines().next().unwrap_or("").trim();
    if password.is_empty() {
        return Err(err("the first line is empty".into()));
    }
    Ok(password.to_owned())
}

/// A TLS file's path as zenoh takes it, once it is known to be readable (zenoh's own error on
/// a missing file does not name it).
fn readable(path: &std::path::Path) -> Result<String, NetError> {
    std::fs::File::open(path).map_err(|e| NetError::TlsFile {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    path.to_str()
        .map(str::to_owned)
        .ok_or_else(|| NetError::TlsFile {
            path: path.display().to_string(),
            message: "not valid UTF-8".into(),
        })
}

impl ZenohArgs {
    /// Arguments for a client that connects to `endpoint` (used by tests and `tap train`).
    pub fn connect_to(endpoint: &str) -> Self {
        Self {
            connect: vec![endpoint.to_owned()],
            ..Self::default()
        }
    }

    /// These arguments, connecting to the local default rendezvous (`tcp/127.0.0.1:7447`)
    /// when neither an endpoint nor a configuration file says where to go.
    pub fn or_local_default(mut self) -> Self {
        if self.connect.is_empty() && self.config_file.is_none() {
            self.connect.push(DEFAULT_ENDPOINT.into());
        }
        self
    }

    /// Arguments for a router that listens on `endpoint`.
    pub fn listen_on(endpoint: &str) -> Self {
        Self {
            listen: vec![endpoint.to_owned()],
            ..Self::default()
        }
    }

    /// Builds the zenoh configuration; `default_mode` applies when `--mode` is not given.
    pub fn to_config(&self, default_mode: &str) -> Result<zenoh::Config, NetError> {
        let mut config = match &self.config_file {
            Some(path) => zenoh::Config::from_file(path).map_err(|e| NetError::Config {
                key: path.display().to_string(),
                message: e.to_string(),
            })?,
            None => zenoh::Config::default(),
        };
        let mode = self.mode.as_deref().unwrap_or(default_mode);
        if !matches!(mode, "peer" | "client" | "router") {
            return Err(NetError::Config {
                key: "mode".into(),
                message: format!("`{mode}` is not one of peer, client, router"),
            });
        }
        insert(&mut config, "mode", &format!("\"{mode}\""))?;
        let multicast = if self.multicast_scouting {
            "true"
        } else {
            "false"
        };
        insert(&mut config, "scouting/multicast/enabled", multicast)?;
        if self.config_file.is_none() {
            insert(&mut config, "scouting/gossip/enabled", "false")?;
            // Without this, a peer listens on every interface on a random port.
            insert(&mut config, "listen/endpoints", &json_list(&self.listen))?;
            // A peer retries forever in the background; a client waits for its router.
            insert(&mut config, "connect/timeout_ms", "-1")?;
            insert(&mut config, "connect/exit_on_failure", "false")?;
        } else if !self.listen.is_empty() {
            insert(&mut config, "listen/endpoints", &json_list(&self.listen))?;
        }
        if !self.connect.is_empty() {
            insert(&mut config, "connect/endpoints", &json_list(&self.connect))?;
        }
        if let (Some(user), Some(path)) = (&self.user, &self.password_file) {
            let password = read_password(path)?;
            insert(
                &mut config,
                "transport/auth/usrpwd/user",
                &json_string(user),
            )?;
            insert(
                &mut config,
                "transport/auth/usrpwd/password",
                &json_string(&password),
            )?;
        }
        if let (Some(ca), Some(cert), Some(key)) = (&self.tls_ca, &self.tls_cert, &self.tls_key) {
            let tls = "transport/link/tls";
            for (name, path) in [
                ("root_ca_certificate", ca),
                ("connect_certificate", cert),
                ("connect_private_key", key),
                ("listen_certificate", cert),
                ("listen_private_key", key),
            ] {
                let path = readable(path)?;
                insert(&mut config, &format!("{tls}/{name}"), &json_string(&path))?;
            }
            insert(&mut config, &format!("{tls}/enable_mtls"), "true")?;
        }
        for kv in &self.cfg {
            let (key, value) = kv.split_once(':').ok_or_else(|| NetError::Config {
                key: kv.clone(),
                message: "expected KEY:VALUE".into(),
            })?;
            insert(&mut config, key, value)?;
        }
        Ok(config)
    }

    /// Opens a session; `default_mode` applies when `--mode` is not given.
    pub async fn open(&self, default_mode: &str) -> Result<zenoh::Session, NetError> {
        let config = self.to_config(default_mode)?;
        zenoh::open(config)
            .await
            .map_err(|e| NetError::Open(e.to_string()))
    }
}
