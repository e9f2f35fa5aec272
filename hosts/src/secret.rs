//! The run's secret: a file the listener makes (mode 0600) and each actor
//! host is given a copy of. It names the run (the key expressions' prefix)
//! and holds the password Zenoh's user-password authentication checks
//! when a host opens a session: a process without it is refused there.

use crate::error::SecretError;
use serde::{Deserialize, Serialize};
use std::io::{Read, Write};
use std::os::unix::fs::{DirBuilderExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// Zenoh's user name for every host of a run; the password is the secret.
pub const USER: &str = "skyfleet";

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Secret {
    /// The run's id: `skyfleet/<run>/...` is every key of the run.
    pub run: String,
    /// 32 hex digits from the kernel's random source.
    pub password: String,
}

impl Secret {
    /// Reads `path`, or makes it (0600) if it does not exist and `make`.
    pub fn load_or_make(path: &Path, make: bool) -> Result<Secret, SecretError> {
        match std::fs::metadata(path) {
            Ok(m) => {
                if m.permissions().mode() & 0o077 != 0 {
                    return Err(SecretError::Open {
                        path: path.to_path_buf(),
                        why: format!(
                            "mode {:o} lets other users read it (chmod 600)",
                            m.permissions().mode() & 0o777
                        ),
                    });
                }
                let text = std::fs::read_to_string(path).map_err(|e| SecretError::Io {
                    path: path.to_path_buf(),
                    source: e,
                })?;
                let s: Secret = serde_json::from_str(&text).map_err(|e| SecretError::Open {
                    path: path.to_path_buf(),
                    why: e.to_string(),
                })?;
                s.check(path)?;
                Ok(s)
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound && make => Secret::make(path),
            Err(e) => Err(SecretError::Io {
                path: path.to_path_buf(),
                source: e,
            }),
        }
    }

    fn make(path: &Path) -> Result<Secret, SecretError> {
        let io = |e| SecretError::Io {
            path: path.to_path_buf(),
            source: e,
        };
        let s = Secret {
            run: format!("h{}", random_hex(6).map_err(io)?),
            password: random_hex(16).map_err(io)?,
        };
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(path)
            .map_err(io)?;
        let json = serde_json::to_string(&s).expect("a secret serialises");
        writeln!(f, "{json}").map_err(io)?;
        Ok(s)
    }

    fn check(&self, path: &Path) -> Result<(), SecretError> {
        let bad = |why: &str| SecretError::Open {
            path: path.to_path_buf(),
            why: why.to_string(),
        };
        if self.run.is_empty()
            || self.run.len() > 32
            || !self.run.chars().all(|c| c.is_ascii_alphanumeric())
        {
            return Err(bad("`run` must be 1 to 32 letters or digits"));
        }
        if self.password.len() < 16 {
            return Err(bad("`password` must be at least 16 characters"));
        }
        Ok(())
    }

    /// The dictionary file Zenoh checks a connecting host's credentials against
    /// (`user:password`), written 0600 in a private directory of this
    /// process; removed when the returned guard drops.
    pub fn dictionary(&self) -> Result<Dictionary, SecretError> {
        let dir = std::env::temp_dir().join(format!("skyfleet-hosts-{}", std::process::id()));
        let io = |e| SecretError::Io {
            path: dir.clone(),
            source: e,
        };
        std::fs::DirBuilder::new()
            .mode(0o700)
            .recursive(true)
            .create(&dir)
            .map_err(io)?;
        let path = dir.join("dictionary");
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .mode(0o600)
            .open(&path)
            .map_err(io)?;
        writeln!(f, "{USER}:{}", self.password).map_err(io)?;
        Ok(Dictionary { dir, path })
    }
}

/// A dictionary file, removed with its directory on drop.
pub struct Dictionary {
    dir: PathBuf,
    pub path: PathBuf,
}

impl Drop for Dictionary {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// `bytes` random bytes from the kernel, as hex.
pub fn random_hex(bytes: usize) -> std::io::Result<String> {
    let mut buf = vec![0u8; bytes];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut buf)?;
    Ok(buf.iter().map(|b| format!("{b:02x}")).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_made_secret_reads_back_and_others_may_not_read_it() {
        let dir = std::env::temp_dir().join(format!("sf-secret-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("run.secret");
        let _ = std::fs::remove_file(&path);
        let made = Secret::load_or_make(&path, true).unwrap();
        let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        let read = Secret::load_or_make(&path, false).unwrap();
        assert_eq!((made.run, made.password), (read.run, read.password));
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
        let err = Secret::load_or_make(&path, false).unwrap_err().to_string();
        assert!(err.contains("chmod 600"), "{err}");
        std::fs::remove_file(&path).unwrap();
        let err = Secret::load_or_make(&path, false).unwrap_err().to_string();
        assert!(err.contains("run.secret"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
