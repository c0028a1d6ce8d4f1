"""Start `hybrid-impulse serve` as a child process on an ephemeral loopback port (bench, tests)."""
import os
import re
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

LISTENING = re.compile(r"Uvicorn running on (http://127\.0\.0\.1:\d+)")
ROOT = Path(__file__).resolve().parents[1]


def start_server(data_dir, log_path, *args, env=None, timeout_s=120):
    """(process, base URL) once the server answers /healthz; its output goes to `log_path`."""
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "cli.main", "serve", "--host", "127.0.0.1", "--port", "0",
             "--data-dir", str(data_dir), *args],
            cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})})
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = LISTENING.search(Path(log_path).read_text())
        if found:
            with urllib.request.urlopen(f"{found.group(1)}/healthz", timeout=10) as response:
                if response.status == 200:
                    return proc, found.group(1)
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    raise RuntimeError(f"the server did not start; its log:\n{Path(log_path).read_text()}")
