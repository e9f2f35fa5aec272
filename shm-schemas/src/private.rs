//! Each user's own iceoryx2: a private directory (0700) for the node and
//! service records, and a random prefix for the shared-memory files, so a
//! process of another user can neither see, open nor block a run's files.
//! Every side of a run (daemon, agents, learner, the Python package)
//! derives both from the same rule (docs/protocol.md, "Isolation").

use iceoryx2::prelude::*;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
use std::path::{Path as FsPath, PathBuf};
use std::sync::{Arc, LazyLock};

/// Overrides where the private directory is.
pub const RUNTIME_DIR_ENV: &str = "SKYFLEET_RUNTIME_DIR";
/// The file in the private directory that holds the prefix.
pub const PREFIX_FILE: &str = "iox2-prefix";
/// Where the shared-memory files are (POSIX shm_open on Linux).
pub const SHM_DIR: &str = "/dev/shm";

/// Why this user's private iceoryx2 cannot be set up. Clone (the io
/// errors shared) because the set-up is made once and asked for often.
#[derive(Clone, Debug, thiserror::Error)]
pub enum PrivateError {
    /// A file operation failed: what was being done, on which path.
    #[error("{what} {}: {source}", path.display())]
    Io {
        what: &'static str,
        path: PathBuf,
        #[source]
        source: Arc<std::io::Error>,
    },
    #[error(
        "{} is not a directory of uid {uid} (it belongs to uid {owner}): another user could \
         read or block skyfleet's runs there; remove it, or set {RUNTIME_DIR_ENV} to a \
         directory of your own",
        dir.display()
    )]
    NotOurs { dir: PathBuf, uid: u32, owner: u32 },
    #[error("{} holds `{text}`, not a prefix sf_<16 hex digits>_; remove it", file.display())]
    BadPrefix { file: PathBuf, text: String },
    /// A shared-memory file of our prefix that another user owns: planted.
    #[error("{SHM_DIR}/{name} has this user's prefix but belongs to uid {owner}: refused")]
    Planted { name: String, owner: u32 },
    /// iceoryx2 refuses the root path or the prefix as a name.
    #[error("{what} cannot be iceoryx2's {role}: {source:?}")]
    Name {
        what: String,
        role: &'static str,
        #[source]
        source: SemanticStringError,
    },
}

fn io(what: &'static str, path: &FsPath) -> impl FnOnce(std::io::Error) -> PrivateError {
    let path = path.to_path_buf();
    move |e| PrivateError::Io {
        what,
        path,
        source: Arc::new(e),
    }
}

/// The private directory: `$SKYFLEET_RUNTIME_DIR`, else
/// `$XDG_RUNTIME_DIR/skyfleet`, else `/tmp/skyfleet-<uid>`.
pub fn runtime_dir(uid: u32) -> PathBuf {
    let var = |name| std::env::var_os(name).filter(|v| !v.is_empty());
    if let Some(d) = var(RUNTIME_DIR_ENV) {
        return PathBuf::from(d);
    }
    if let Some(d) = var("XDG_RUNTIME_DIR") {
        return PathBuf::from(d).join("skyfleet");
    }
    PathBuf::from(format!("/tmp/skyfleet-{uid}"))
}

pub fn euid() -> u32 {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() }
}

/// This user's iceoryx2 config (root path and prefix), made once.
pub fn config() -> Result<&'static Config, PrivateError> {
    static CONFIG: LazyLock<Result<Config, PrivateError>> = LazyLock::new(make);
    CONFIG.as_ref().map_err(Clone::clone)
}

/// This user's shared-memory file prefix.
pub fn prefix() -> Result<&'static str, PrivateError> {
    static PREFIX: LazyLock<Result<String, PrivateError>> =
        LazyLock::new(|| prefix_in(&runtime_dir(euid())));
    PREFIX.as_deref().map_err(Clone::clone)
}

fn make() -> Result<Config, PrivateError> {
    let prefix = prefix()?;
    let root = runtime_dir(euid()).join("iceoryx2");
    private_dir(&root)?;
    let mut config = Config::default();
    let root_text = format!("{}/", root.display());
    let path = Path::new(root_text.as_bytes()).map_err(|source| PrivateError::Name {
        what: root.display().to_string(),
        role: "root",
        source,
    })?;
    config.global.set_root_path(&path);
    config.global.prefix =
        FileName::new(prefix.as_bytes()).map_err(|source| PrivateError::Name {
            what: prefix.to_string(),
            role: "file prefix",
            source,
        })?;
    // Every node's drop would pass over every node of the user to remove
    // the dead ones: seconds on a loaded machine, between a fault and the
    // run's end. The daemon and the launcher remove them where a run
    // starts and ends instead; creating a node or opening a service still does.
    config.global.node.cleanup_dead_nodes_on_destruction = false;
    Ok(config)
}

/// `dir` exists, is a directory (not a link), is ours, and only we may enter it.
pub fn private_dir(dir: &FsPath) -> Result<(), PrivateError> {
    let uid = euid();
    if let Some(parent) = dir.parent()
        && !parent.exists()
    {
        std::fs::create_dir_all(parent).map_err(io("creating", parent))?;
    }
    match std::fs::DirBuilder::new().mode(0o700).create(dir) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(io("creating", dir)(e)),
    }
    let m = std::fs::symlink_metadata(dir).map_err(io("looking at", dir))?;
    if !m.is_dir() || m.uid() != uid {
        return Err(PrivateError::NotOurs {
            dir: dir.to_path_buf(),
            uid,
            owner: m.uid(),
        });
    }
    if m.mode() & 0o077 != 0 {
        std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700))
            .map_err(io("making private", dir))?;
    }
    Ok(())
}

/// The prefix kept in `dir`: made once, at random, so another user cannot
/// guess the names of a run's files before they exist.
fn prefix_in(dir: &FsPath) -> Result<String, PrivateError> {
    private_dir(dir)?;
    let file = dir.join(PREFIX_FILE);
    if !file.exists() {
        let mut bytes = [0u8; 8];
        use std::io::Read;
        std::fs::File::open("/dev/urandom")
            .and_then(|mut f| f.read_exact(&mut bytes))
            .map_err(io("reading", FsPath::new("/dev/urandom")))?;
        let hex: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
        // Written aside, then linked: a process racing us reads a whole file.
        let aside = dir.join(format!(".{PREFIX_FILE}.{}", std::process::id()));
        std::fs::write(&aside, format!("sf_{hex}_\n")).map_err(io("writing", &aside))?;
        let linked = std::fs::hard_link(&aside, &file);
        let _ = std::fs::remove_file(&aside);
        if let Err(e) = linked
            && e.kind() != std::io::ErrorKind::AlreadyExists
        {
            return Err(io("writing", &file)(e));
        }
    }
    let text = std::fs::read_to_string(&file).map_err(io("reading", &file))?;
    let prefix = text.trim().to_string();
    let valid = prefix.len() == 20
        && prefix.starts_with("sf_")
        && prefix.ends_with('_')
        && prefix[3..19].bytes().all(|b| b.is_ascii_hexdigit());
    if !valid {
        return Err(PrivateError::BadPrefix { file, text: prefix });
    }
    Ok(prefix)
}

/// iceoryx2 makes its machine-wide management segments writable by every
/// user; ours are made ours alone (a file of our prefix that another user
/// owns is refused: it was planted).
pub fn seal_shared_segments() -> Result<(), PrivateError> {
    let prefix = prefix()?;
    let uid = euid();
    let Ok(entries) = std::fs::read_dir(SHM_DIR) else {
        return Ok(());
    };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if !name.starts_with(prefix) {
            continue;
        }
        let Ok(m) = entry.path().symlink_metadata() else {
            continue;
        };
        if m.uid() != uid {
            return Err(PrivateError::Planted {
                name: name.to_string(),
                owner: m.uid(),
            });
        }
        if m.mode() & 0o077 != 0 {
            std::fs::set_permissions(entry.path(), std::fs::Permissions::from_mode(0o600))
                .map_err(io("making private", &entry.path()))?;
        }
    }
    Ok(())
}
