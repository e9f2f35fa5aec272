"""This user's own iceoryx2, as the Rust side makes it (shm-schemas/src/private.rs,
docs/protocol.md "Isolation"): a private directory (0700) for the node and
service records, and a random prefix for the shared-memory files."""

import os
import stat

import iceoryx2 as iox2

from ._schema import PREFIX_FILE, RUNTIME_DIR_ENV, SHM_DIR


def runtime_dir():
    """$SKYFLEET_RUNTIME_DIR, else $XDG_RUNTIME_DIR/skyfleet, else /tmp/skyfleet-<uid>."""
    if os.environ.get(RUNTIME_DIR_ENV):
        return os.environ[RUNTIME_DIR_ENV]
    if os.environ.get("XDG_RUNTIME_DIR"):
        return os.path.join(os.environ["XDG_RUNTIME_DIR"], "skyfleet")
    return f"/tmp/skyfleet-{os.geteuid()}"


def _private_dir(path):
    os.makedirs(os.path.dirname(path) or "/", exist_ok=True)
    try:
        os.mkdir(path, 0o700)
    except FileExistsError:
        pass
    st = os.lstat(path)
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.geteuid():
        raise PermissionError(
            f"{path} is not a directory of uid {os.geteuid()} (it belongs to uid {st.st_uid}): "
            "another user could read or block skyfleet's runs there; remove it, or set "
            "SKYFLEET_RUNTIME_DIR to a directory of your own")
    if st.st_mode & 0o077:
        os.chmod(path, 0o700)


def prefix():
    """The prefix in the private directory, made once at random."""
    d = runtime_dir()
    _private_dir(d)
    path = os.path.join(d, PREFIX_FILE)
    if not os.path.exists(path):
        aside = os.path.join(d, f".{PREFIX_FILE}.{os.getpid()}")
        with open(aside, "w") as f:
            f.write(f"sf_{os.urandom(8).hex()}_\n")
        try:
            os.link(aside, path)
        except FileExistsError:
            pass
        finally:
            os.unlink(aside)
    with open(path) as f:
        p = f.read().strip()
    if not (len(p) == 20 and p.startswith("sf_") and p.endswith("_")
            and all(c in "0123456789abcdef" for c in p[3:19])):
        raise PermissionError(f"{path} holds {p!r}, not a prefix sf_<16 hex digits>_; remove it")
    return p


def config():
    """This user's iceoryx2 config: the root path and prefix every side of a run uses."""
    root = os.path.join(runtime_dir(), "iceoryx2")
    p = prefix()
    _private_dir(root)
    c = iox2.config.default()
    c.global_cfg.root_path = iox2.Path.new(root + "/")
    c.global_cfg.prefix = iox2.FileName.new(p)
    # As the Rust side: a node's drop does not pass over every node (the
    # daemon and the launcher remove the dead where a run starts and ends).
    c.global_cfg.node.cleanup_dead_nodes_on_destruction = False
    return c


def seal_shared_segments():
    """iceoryx2 makes its machine-wide management segments writable by every
    user; this user's are made its alone."""
    p = prefix()
    for name in os.listdir(SHM_DIR):
        if not name.startswith(p):
            continue
        path = os.path.join(SHM_DIR, name)
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            continue
        if st.st_uid != os.geteuid():
            raise PermissionError(f"{path} has this user's prefix but belongs to uid {st.st_uid}: refused")
        if st.st_mode & 0o077:
            os.chmod(path, 0o600)


def node(name):
    """A node in this user's private iceoryx2."""
    n = iox2.NodeBuilder.new().config(config()).name(iox2.NodeName.new(name)).create(iox2.ServiceType.Ipc)
    seal_shared_segments()
    return n
