"""A throwaway PostgreSQL cluster on a free loopback port, for the tests of the shared buffer.

The server binaries (`initdb`, `pg_ctl`) refuse to run as root, so as root (CI) they run as the
`postgres` user, in a data directory that user owns. A machine without them, or where the
cluster cannot start, raises PostgresUnavailable: the fixture skips, or fails under CI=true.
"""
import getpass
import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from contextlib import contextmanager
from pathlib import Path


class PostgresUnavailable(RuntimeError):
    """No PostgreSQL server binaries, or the throwaway cluster would not start."""


def server_bindir():
    """The directory holding initdb and pg_ctl: the newest /usr/lib/postgresql/*/bin, pg_config's, or PATH's."""
    for candidate in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True):
        if os.access(os.path.join(candidate, "initdb"), os.X_OK) and os.access(os.path.join(candidate, "pg_ctl"), os.X_OK):
            return candidate
    pg_config = shutil.which("pg_config")
    if pg_config is not None:
        found = subprocess.run([pg_config, "--bindir"], capture_output=True, text=True).stdout.strip()
        if found and os.access(os.path.join(found, "initdb"), os.X_OK):
            return found
    initdb = shutil.which("initdb")
    if initdb is not None and shutil.which("pg_ctl") is not None:
        return os.path.dirname(initdb)
    raise PostgresUnavailable("no PostgreSQL server binaries (initdb, pg_ctl) on this machine")


def free_port():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _as_server_user(argv):
    """`argv` as the user that may run the server: postgres when we are root, else ourselves."""
    if os.geteuid() != 0:
        return argv
    runuser = shutil.which("runuser")
    if runuser is None:
        raise PostgresUnavailable("running as root and no `runuser` to start PostgreSQL as the postgres user")
    return [runuser, "-u", "postgres", "--", *argv]


def _owner():
    """(uid, gid) the cluster's files belong to."""
    if os.geteuid() != 0:
        return os.getuid(), os.getgid()
    try:
        entry = pwd.getpwnam("postgres")
    except KeyError:
        raise PostgresUnavailable("running as root and there is no postgres user to run the server") from None
    return entry.pw_uid, entry.pw_gid


@contextmanager
def postgres_cluster():
    """Yield the URL of a fresh cluster's `postgres` database (trust login on loopback), then
    stop it (immediately: nothing in it outlives the test) and remove its files."""
    bindir = server_bindir()
    uid, gid = _owner()
    # Under /tmp, not the test's tmp_path: pytest's directories are private to root.
    root = Path(tempfile.mkdtemp(prefix="hybrid-impulse-pg-"))
    data, sockets, log = root / "data", root / "sockets", root / "server.log"
    try:
        for path in (root, sockets):
            path.mkdir(exist_ok=True)
            os.chown(path, uid, gid)
        user = "postgres" if os.geteuid() == 0 else getpass.getuser()
        init = subprocess.run(_as_server_user([f"{bindir}/initdb", "-D", str(data), "-U", user, "--auth=trust",
                                               "--no-instructions", "-E", "UTF8"]),
                              capture_output=True, text=True)
        if init.returncode != 0:
            raise PostgresUnavailable(f"initdb failed: {init.stderr.strip() or init.stdout.strip()}")
        port = free_port()
        options = f"-p {port} -k {sockets} -c listen_addresses=127.0.0.1 -c max_connections=40"
        started = subprocess.run(_as_server_user([f"{bindir}/pg_ctl", "-D", str(data), "-l", str(log), "-o", options,
                                                  "-w", "-t", "60", "start"]), capture_output=True, text=True)
        if started.returncode != 0:
            text = log.read_text() if log.exists() else ""
            raise PostgresUnavailable(f"pg_ctl start failed: {started.stderr.strip()} {text[-2000:]}")
        try:
            yield f"postgresql://{user}@127.0.0.1:{port}/postgres"
        finally:
            subprocess.run(_as_server_user([f"{bindir}/pg_ctl", "-D", str(data), "-m", "immediate", "-w", "stop"]),
                           capture_output=True, text=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)
