"""A real `hybrid-impulse serve` process on loopback, on an ephemeral port, for the tests that need one."""
import os
import re
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
LISTENING = re.compile(r"Uvicorn running on (http://127\.0\.0\.1:\d+)")


def start_server(data_dir, log_path, *args, env=None):
    """Start the server; (process, base URL) once it listens. Its output goes to `log_path`."""
    log = open(log_path, "w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", "0",
         "--data-dir", str(data_dir), "--log-level", "info", *args],
        cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})})
    log.close()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        match = LISTENING.search(Path(log_path).read_text())
        if match:
            url = match.group(1)
            if httpx.get(f"{url}/healthz", timeout=5).status_code == 200:
                return proc, url
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}:\n{Path(log_path).read_text()}")
        time.sleep(0.05)
    proc.kill()
    raise RuntimeError(f"server did not start:\n{Path(log_path).read_text()}")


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
