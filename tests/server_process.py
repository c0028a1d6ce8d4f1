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
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
