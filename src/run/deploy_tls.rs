//! A TLS deployment: a certificate authority, one certificate per process, and the router's
//! configuration that admits only those certificates and binds each actor's to its own episode
//! key (what `tap deploy tls` writes).
//!
//! # What it writes into the output folder
//! - `ca.pem` (give it to every process) and `ca.key` (keep it off the hosts; it makes new
//!   certificates);
//! - `router.pem` / `router.key`, valid for the router's names and addresses;
//! - `replay`, `learner`, `evaluator`, `observer` (`.pem` / `.key`), common name = the role;
//! - `actor-<id>.pem` / `.key` per actor, common name `actor-<id>`;
//! - with [`TlsDeployment::actor_pool`], `actor-pool.pem` / `.key`: one certificate that many
//!   actors share (the replicas of a compose service, which cannot each hold their own), allowed
//!   to publish episodes under any id, as every actor is with passwords;
//! - `router-tls.json5`: the access rules of `deploy/zenoh/router-secure.json5` (the same roles,
//!   the same keys) with identities taken from certificates instead of passwords, mutual TLS on
//!   `tls/0.0.0.0:7447`, and one policy per actor whose only episode key is
//!   `tap/*/episodes/<id>` (and its shards' `tap/*/episodes/<id>/*`): an actor cannot publish
//!   as another.
//!
//! Private keys are written readable by their owner only, unless
//! [`TlsDeployment::keys_readable`]: then by everyone, in a folder only its owner may enter, for
//! containers that run as another user and get each file bind-mounted (`ca.key` stays private).
//!
//! A process then runs with `--connect tls/<router>:7447 --tls-ca ca.pem --tls-cert <name>.pem
//! --tls-key <name>.key`, and the router with `tap router --zenoh-config router-tls.json5`.

use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair,
    KeyUsagePurpose,
};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// The role rules the TLS configuration starts from (identities by user name there).
const ROUTER_SECURE: &str = include_str!("../../deploy/zenoh/router-secure.json5");

/// The roles with one certificate each (the actors have one each too, by id).
pub const ROLES: [&str; 4] = ["replay", "learner", "evaluator", "observer"];

/// The rule of the role configuration that lets actors publish episodes under any id; each
/// actor gets its own, narrowed to its id, instead, and only the actor pool keeps it.
const ANY_EPISODES_RULE: &str = "publish-episodes";

/// The common name of the certificate that a pool of actors shares.
pub const ACTOR_POOL: &str = "actor-pool";

/// What went wrong making a deployment.
#[derive(Debug, thiserror::Error)]
pub enum DeployError {
    /// An actor id that cannot stand in a key (or a common name).
    #[error("actor id: {0}")]
    ActorId(String),
    /// Certificate generation failed.
    #[error("generating the certificate of {name}: {message}")]
    Certificate {
        /// Whose certificate.
        name: String,
        /// rcgen's message.
        message: String,
    },
    /// The role configuration is not what this module expects.
    #[error("deploy/zenoh/router-secure.json5: {0}")]
    Template(String),
    /// A file could not be written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
}

/// What to make.
#[derive(Clone, Debug)]
pub struct TlsDeployment {
    /// Actor ids, one certificate and one episode key each.
    pub actors: Vec<String>,
    /// Also a certificate ([`ACTOR_POOL`]) that any number of actors share, which may publish
    /// episodes under any id.
    pub actor_pool: bool,
    /// Names and addresses the router is reached at (DNS names or IPs), e.g. `router`,
    /// `localhost`, `127.0.0.1`, a host's public name.
    pub router_names: Vec<String>,
    /// Where the router's configuration says the certificates are (the folder as the router
    /// sees it: the output folder, or where a container mounts it).
    pub cert_dir_in_config: PathBuf,
    /// Days the certificates are valid.
    pub days: u32,
    /// Private keys (but the CA's) readable by everyone, the folder by its owner only.
    pub keys_readable: bool,
}

/// One generated certificate with its key.
struct Issued {
    cert_pem: String,
    key_pem: String,
}

fn cert_error(name: &str) -> impl Fn(rcgen::Error) -> DeployError + '_ {
    move |e| DeployError::Certificate {
        name: name.to_owned(),
        message: e.to_string(),
    }
}

fn validity(params: &mut CertificateParams, days: u32) {
    let now = time::OffsetDateTime::now_utc();
    params.not_before = now - time::Duration::days(1);
    params.not_after = now + time::Duration::days(i64::from(days));
}

/// The certificate authority.
fn authority(days: u32) -> Result<(rcgen::Certificate, KeyPair), DeployError> {
    let err = cert_error("the CA");
    let key = KeyPair::generate().map_err(&err)?;
    let mut params = CertificateParams::new(Vec::<String>::new()).map_err(&err)?;
    params
        .distinguished_name
        .push(DnType::CommonName, "tap deployment CA");
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    params.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::CrlSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    validity(&mut params, days);
    let cert = params.self_signed(&key).map_err(&err)?;
    Ok((cert, key))
}

/// A certificate for `common_name`, valid for `names` (DNS names or IP addresses), for both
/// ends of a link (a process that listens, like a replay that is its own router, serves it too).
fn issue(
    common_name: &str,
    names: &[String],
    ca: &(rcgen::Certificate, KeyPair),
    days: u32,
) -> Result<Issued, DeployError> {
    let err = cert_error(common_name);
    let key = KeyPair::generate().map_err(&err)?;
    let mut params = CertificateParams::new(names.to_vec()).map_err(&err)?;
    params
        .distinguished_name
        .push(DnType::CommonName, common_name);
    params.key_usages = vec![
        KeyUsagePurpose::DigitalSignature,
        KeyUsagePurpose::KeyEncipherment,
    ];
    params.extended_key_usages = vec![
        ExtendedKeyUsagePurpose::ServerAuth,
        ExtendedKeyUsagePurpose::ClientAuth,
    ];
    validity(&mut params, days);
    let cert = params.signed_by(&key, &ca.0, &ca.1).map_err(&err)?;
    Ok(Issued {
        cert_pem: cert.pem(),
        key_pem: key.serialize_pem(),
    })
}

/// The common name of actor `id`'s certificate.
pub fn actor_common_name(id: &str) -> String {
    format!("actor-{id}")
}

/// The router's configuration for `deployment`, from the role rules.
pub fn router_config(deployment: &TlsDeployment) -> Result<Value, DeployError> {
    let template = |m: &str| DeployError::Template(m.to_owned());
    let mut config: Value =
        json5::from_str(ROUTER_SECURE).map_err(|e| DeployError::Template(e.to_string()))?;
    let dir = &deployment.cert_dir_in_config;
    let file = |name: &str| Value::String(dir.join(name).display().to_string());
    config["listen"] = json!({ "endpoints": ["tls/0.0.0.0:7447"] });
    config["transport"] = json!({
        "link": {
            "protocols": ["tls"],
            "tls": {
                "root_ca_certificate": file("ca.pem"),
                "listen_certificate": file("router.pem"),
                "listen_private_key": file("router.key"),
                "enable_mtls": true,
            }
        }
    });
    let acl = config
        .get_mut("access_control")
        .ok_or_else(|| template("no access_control"))?;
    let policies = acl["policies"]
        .as_array()
        .ok_or_else(|| template("no policies"))?
        .clone();
    let actor_policy = policies
        .iter()
        .find(|p| p["id"] == "actor")
        .ok_or_else(|| template("no actor policy"))?;
    let actor_rules: Vec<Value> = actor_policy["rules"]
        .as_array()
        .ok_or_else(|| template("the actor policy has no rules"))?
        .iter()
        .filter(|r| *r != ANY_EPISODES_RULE)
        .cloned()
        .collect();
    let mut subjects: Vec<Value> = ROLES
        .iter()
        .map(|role| json!({ "id": role, "cert_common_names": [role] }))
        .collect();
    let mut policies: Vec<Value> = policies
        .into_iter()
        .filter(|p| p["id"] != "actor")
        .collect();
    let rules = acl["rules"]
        .as_array_mut()
        .ok_or_else(|| template("no rules"))?;
    if deployment.actor_pool {
        subjects.push(json!({ "id": ACTOR_POOL, "cert_common_names": [ACTOR_POOL] }));
        let mut pool = actor_rules.clone();
        pool.push(Value::String(ANY_EPISODES_RULE.into()));
        policies.push(json!({ "id": ACTOR_POOL, "subjects": [ACTOR_POOL], "rules": pool }));
    } else {
        rules.retain(|r| r["id"] != ANY_EPISODES_RULE);
    }
    for id in &deployment.actors {
        let name = actor_common_name(id);
        let rule = format!("{ANY_EPISODES_RULE}-{id}");
        rules.push(json!({
            "id": rule,
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["put"],
            "key_exprs": [format!("tap/*/episodes/{id}"), format!("tap/*/episodes/{id}/*")],
        }));
        subjects.push(json!({ "id": name, "cert_common_names": [name] }));
        let mut own = actor_rules.clone();
        own.push(Value::String(rule));
        policies.push(json!({ "id": name, "subjects": [name], "rules": own }));
    }
    acl["subjects"] = Value::Array(subjects);
    acl["policies"] = Value::Array(policies);
    Ok(config)
}

fn set_mode(path: &Path, mode: u32) -> Result<(), DeployError> {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode)).map_err(|source| {
        DeployError::Io {
            path: path.to_owned(),
            source,
        }
    })
}

/// Writes `text` to `path` with permissions `mode`.
fn write(path: &Path, text: &str, mode: u32) -> Result<(), DeployError> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    // Private while the text goes in, so a key is never readable by others on the way: a new
    // file is created 0600, and a replaced one, which would keep its mode, is made 0600 first.
    if path.exists() {
        set_mode(path, 0o600)?;
    }
    std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(path)
        .and_then(|mut file| file.write_all(text.as_bytes()))
        .map_err(|source| DeployError::Io {
            path: path.to_owned(),
            source,
        })?;
    set_mode(path, mode)
}

/// Writes the deployment into `out` (see the module's doc); returns the files written.
pub fn write_deployment(
    out: &Path,
    deployment: &TlsDeployment,
) -> Result<Vec<PathBuf>, DeployError> {
    if deployment.actors.is_empty() && !deployment.actor_pool {
        return Err(DeployError::ActorId(
            "no actor certificate asked for (name actors, or the actor pool)".into(),
        ));
    }
    for id in &deployment.actors {
        tap_proto::keys::check_process_id(id).map_err(DeployError::ActorId)?;
        if actor_common_name(id) == ACTOR_POOL {
            return Err(DeployError::ActorId(format!(
                "{id}: its certificate would be the actor pool's ({ACTOR_POOL})"
            )));
        }
    }
    std::fs::create_dir_all(out).map_err(|source| DeployError::Io {
        path: out.to_owned(),
        source,
    })?;
    if deployment.keys_readable {
        set_mode(out, 0o700)?;
    }
    let ca = authority(deployment.days)?;
    let mut written = Vec::new();
    let mut save = |name: &str, text: &str, mode: u32| -> Result<(), DeployError> {
        let path = out.join(name);
        write(&path, text, mode)?;
        written.push(path);
        Ok(())
    };
    let key_mode = if deployment.keys_readable {
        0o644
    } else {
        0o600
    };
    save("ca.pem", &ca.0.pem(), 0o644)?;
    save("ca.key", &ca.1.serialize_pem(), 0o600)?;
    let mut names: Vec<(String, Vec<String>)> =
        vec![("router".into(), deployment.router_names.clone())];
    names.extend(ROLES.iter().map(|r| (r.to_string(), vec![r.to_string()])));
    names.extend(
        deployment
            .actors
            .iter()
            .map(|id| (actor_common_name(id), vec![actor_common_name(id)])),
    );
    if deployment.actor_pool {
        names.push((ACTOR_POOL.into(), vec![ACTOR_POOL.into()]));
    }
    for (name, sans) in &names {
        let issued = issue(name, sans, &ca, deployment.days)?;
        save(&format!("{name}.pem"), &issued.cert_pem, 0o644)?;
        save(&format!("{name}.key"), &issued.key_pem, key_mode)?;
    }
    let config = router_config(deployment)?;
    let text =
        serde_json::to_string_pretty(&config).map_err(|e| DeployError::Template(e.to_string()))?;
    save("router-tls.json5", &text, 0o644)?;
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn deployment() -> TlsDeployment {
        TlsDeployment {
            actors: vec!["a1".into(), "a2".into()],
            router_names: vec!["router".into(), "127.0.0.1".into()],
            actor_pool: false,
            cert_dir_in_config: "/etc/tap/tls".into(),
            days: 30,
            keys_readable: false,
        }
    }

    #[test]
    fn each_actor_may_publish_episodes_under_its_own_id_only() {
        let config = router_config(&deployment()).unwrap();
        let acl = &config["access_control"];
        let rules = acl["rules"].as_array().unwrap();
        assert!(rules.iter().all(|r| r["id"] != ANY_EPISODES_RULE));
        let rule = rules
            .iter()
            .find(|r| r["id"] == "publish-episodes-a1")
            .unwrap();
        assert_eq!(
            rule["key_exprs"],
            json!(["tap/*/episodes/a1", "tap/*/episodes/a1/*"])
        );
        let policy = |id: &str| {
            acl["policies"]
                .as_array()
                .unwrap()
                .iter()
                .find(|p| p["id"] == id)
                .cloned()
                .unwrap()
        };
        let a2 = policy("actor-a2");
        let a2_rules = a2["rules"].as_array().unwrap();
        assert!(a2_rules.contains(&json!("publish-episodes-a2")));
        assert!(!a2_rules.contains(&json!("publish-episodes-a1")));
        assert!(
            a2_rules.contains(&json!("ask-admit")),
            "the rest of an actor's rules"
        );
        assert_eq!(policy("replay")["subjects"], json!(["replay"]));
        let subjects = acl["subjects"].as_array().unwrap();
        assert!(subjects.iter().all(|s| s.get("usernames").is_none()));
        assert!(subjects.contains(&json!({"id": "actor-a1", "cert_common_names": ["actor-a1"]})));
        assert_eq!(
            config["transport"]["link"]["tls"]["enable_mtls"],
            json!(true)
        );
        assert_eq!(
            config["transport"]["link"]["tls"]["root_ca_certificate"],
            json!("/etc/tap/tls/ca.pem")
        );
        assert!(config["transport"].get("auth").is_none());
        // zenoh takes what is written.
        let text = serde_json::to_string(&config).unwrap();
        zenoh::Config::from_json5(&text).unwrap();
    }

    #[test]
    fn the_actor_pool_alone_may_publish_under_any_id() {
        let mut d = deployment();
        d.actor_pool = true;
        let config = router_config(&d).unwrap();
        let acl = &config["access_control"];
        let rules = |id: &str| -> Vec<Value> {
            acl["policies"]
                .as_array()
                .unwrap()
                .iter()
                .find(|p| p["id"] == id)
                .unwrap_or_else(|| panic!("no policy {id}"))["rules"]
                .as_array()
                .unwrap()
                .clone()
        };
        let any = json!(ANY_EPISODES_RULE);
        assert!(rules(ACTOR_POOL).contains(&any));
        assert!(rules(ACTOR_POOL).contains(&json!("ask-admit")));
        assert!(!rules("actor-a1").contains(&any));
        assert!(acl["rules"]
            .as_array()
            .unwrap()
            .iter()
            .any(|r| r["id"] == any));
        assert!(acl["subjects"]
            .as_array()
            .unwrap()
            .contains(&json!({"id": ACTOR_POOL, "cert_common_names": [ACTOR_POOL]})));
        zenoh::Config::from_json5(&serde_json::to_string(&config).unwrap()).unwrap();
    }

    #[test]
    fn keys_are_private_unless_asked_readable_in_a_private_folder() {
        use std::os::unix::fs::PermissionsExt;
        let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        let dir = tempfile::tempdir().unwrap();
        let private = dir.path().join("private");
        write_deployment(&private, &deployment()).unwrap();
        assert_eq!(mode(&private.join("replay.key")), 0o600);
        assert_eq!(mode(&private.join("actor-a1.key")), 0o600);
        assert_eq!(mode(&private.join("replay.pem")), 0o644);
        assert!(!private.join("actor-pool.pem").exists());
        let shared = dir.path().join("shared");
        let mut d = deployment();
        d.actor_pool = true;
        d.keys_readable = true;
        write_deployment(&shared, &d).unwrap();
        assert_eq!(mode(&shared), 0o700);
        assert_eq!(mode(&shared.join("replay.key")), 0o644);
        assert_eq!(mode(&shared.join("actor-pool.key")), 0o644);
        assert_eq!(
            mode(&shared.join("ca.key")),
            0o600,
            "the CA's key stays private"
        );
        // Written again private, the readable keys become private.
        write_deployment(&shared, &deployment()).unwrap();
        assert_eq!(mode(&shared.join("replay.key")), 0o600);
    }

    #[test]
    fn a_deployment_without_actors_or_with_the_pools_name_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut d = deployment();
        d.actors.clear();
        let err = write_deployment(dir.path(), &d).unwrap_err().to_string();
        assert!(err.contains("no actor"), "{err}");
        d.actors.push("pool".into());
        d.actor_pool = true;
        let err = write_deployment(dir.path(), &d).unwrap_err().to_string();
        assert!(err.contains("pool"), "{err}");
    }

    #[test]
    fn an_actor_id_that_cannot_be_a_key_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut d = deployment();
        d.actors.push("a/3".into());
        let err = write_deployment(dir.path(), &d).unwrap_err().to_string();
        assert!(err.contains("a/3"), "{err}");
    }
}
