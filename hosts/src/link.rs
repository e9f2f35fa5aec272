//! Zenoh sessions as a run opens them: peer to peer, no multicast or
//! gossip scouting (only the endpoints named), nothing listening unless
//! `--listen` says so, user-password authentication with the run's secret
//! (the listener checks each host that opens a session), and a short lease
//! so that a cut link is noticed in seconds.

use crate::error::LinkError;
use crate::secret::{Dictionary, Secret, USER};
use zenoh::Wait;

/// A link's lease (ms): a host whose link is cut is noticed within it.
pub const LEASE_MS: u64 = 3_000;

/// An open session and the dictionary file it checks credentials against.
pub struct Link {
    pub session: zenoh::Session,
    _dictionary: Dictionary,
}

/// Where this side of the link stands.
pub enum Side<'a> {
    /// Accepts hosts on this endpoint.
    Listen(&'a str),
    /// Opens a session with the listener on this endpoint, trying for `timeout_ms`.
    Connect { endpoint: &'a str, timeout_ms: u64 },
}

fn set(config: &mut zenoh::Config, key: &str, value: String) -> Result<(), LinkError> {
    config
        .insert_json5(key, &value)
        .map_err(|source| LinkError::Config {
            what: format!("{key} = {value}"),
            source,
        })
}

fn json(s: &str) -> String {
    serde_json::to_string(s).expect("a string serialises")
}

pub fn open(side: Side<'_>, secret: &Secret) -> Result<Link, LinkError> {
    let dictionary = secret.dictionary()?;
    let mut c = zenoh::Config::default();
    set(&mut c, "mode", json("peer"))?;
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "scouting/gossip/enabled", "false".into())?;
    set(&mut c, "transport/link/tx/lease", LEASE_MS.to_string())?;
    set(&mut c, "transport/auth/usrpwd/user", json(USER))?;
    set(
        &mut c,
        "transport/auth/usrpwd/password",
        json(&secret.password),
    )?;
    set(
        &mut c,
        "transport/auth/usrpwd/dictionary_file",
        json(&dictionary.path.display().to_string()),
    )?;
    let endpoint = match side {
        Side::Listen(e) => {
            set(&mut c, "listen/endpoints", format!("[{}]", json(e)))?;
            set(&mut c, "connect/endpoints", "[]".into())?;
            e
        }
        Side::Connect {
            endpoint,
            timeout_ms,
        } => {
            // A peer listens on every address by default: this one does not.
            set(&mut c, "listen/endpoints", "[]".into())?;
            set(&mut c, "connect/endpoints", format!("[{}]", json(endpoint)))?;
            set(&mut c, "connect/timeout_ms", timeout_ms.to_string())?;
            set(&mut c, "connect/exit_on_failure", "true".into())?;
            endpoint
        }
    };
    let session = zenoh::open(c).wait().map_err(|source| LinkError::Open {
        endpoint: endpoint.to_string(),
        source,
    })?;
    Ok(Link {
        session,
        _dictionary: dictionary,
    })
}

/// Maps a Zenoh declaration's error to what was declared.
pub fn declaring(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> LinkError {
    let what = what.into();
    move |source| LinkError::Declare { what, source }
}
