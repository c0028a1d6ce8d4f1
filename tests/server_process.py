"""A real `hybrid-impulse serve` process on loopback, on an ephemeral port, for the tests that need one."""
import signal
import subprocess
from contextlib import contextmanager

from bench.launcher import start_server


@contextmanager
def running_server(data_dir, log_path, *args, env=None):
    proc, url = start_server(data_dir, log_path, *args, env=env)
    try:
        yield proc, url
    finally:
        stop_server(proc)


def stop_server(proc, grace=15):
    """SIGTERM (a clean shutdown), then SIGKILL after `grace` seconds."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
