"""The image's build, without a Docker daemon: the build context its Dockerfile's own COPY lines
take, installed into a fresh virtual environment, must start `hybrid-impulse serve` (the image's
CMD). Its dependencies come from this environment's site-packages, added by path only, so this
checkout's editable install cannot stand in for a file the Dockerfile forgot to copy."""
import os
import re
import shlex
import shutil
import site
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from server_process import stop_server

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = ROOT / "docker" / "Dockerfile"
LISTENING = re.compile(r"Uvicorn running on (http://127\.0\.0\.1:\d+)")


def build_stage_copies(text):
    """[(sources, destination)] of the build stage's COPY lines from the build context (not
    `--from` another stage, not a build argument's directory such as the torch wheels)."""
    copies, workdir = [], "/"
    for line in text.splitlines():
        words = shlex.split(line, comments=True)
        if not words:
            continue
        if words[0] == "FROM" and copies:
            break  # the runtime stage copies from the build stage only
        if words[0] == "WORKDIR":
            workdir = words[1]
        if words[0] != "COPY" or any(w.startswith("--from") for w in words) or "$" in line:
            continue
        *sources, destination = words[1:]
        copies.append((sources, os.path.normpath(os.path.join(workdir, destination))))
    return workdir, copies


def assemble_context(target):
    """The project as the build stage sees it under its WORKDIR, from the Dockerfile's COPY lines."""
    workdir, copies = build_stage_copies(DOCKERFILE.read_text())
    assert copies, "the Dockerfile's build stage copies nothing from the context"
    for sources, destination in copies:
        where = target / os.path.relpath(destination, workdir)
        for source in sources:
            origin = ROOT / source
            # `COPY a b ./` puts each into the directory; `COPY engine engine` names the copy.
            into = where / origin.name if len(sources) > 1 or destination.endswith("/") or where == target else where
            if origin.is_dir():
                shutil.copytree(origin, into, ignore=shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc"))
            else:
                into.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(origin, into)
    return target


def test_the_dockerfile_copies_the_command_and_every_package_it_installs():
    _, copies = build_stage_copies(DOCKERFILE.read_text())
    copied = {source for sources, _ in copies for source in sources}
    assert {"pyproject.toml", "engine", "learner", "service", "cli"} <= copied


def test_the_build_context_installs_into_a_fresh_venv_and_serves(tmp_path):
    context = assemble_context(tmp_path / "src")
    venv = tmp_path / "venv"
    # No pip or setuptools of its own: this environment's, by the path below, build and install.
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    purelib = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                             check=True, capture_output=True, text=True).stdout.strip()
    # Dependencies by path: a .pth line adds a directory, never runs the .pth files inside it.
    Path(purelib, "dependencies.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    installed = subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                                "--no-index", str(context)], capture_output=True, text=True, timeout=300)
    assert installed.returncode == 0, installed.stderr[-3000:]
    log_path = tmp_path / "serve.log"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    with open(log_path, "w") as log:
        proc = subprocess.Popen([str(venv / "bin" / "hybrid-impulse"), "serve", "--host", "127.0.0.1", "--port", "0",
                                 "--data-dir", str(tmp_path / "data")],
                                cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT, env=env)
    try:
        url, deadline = None, time.monotonic() + 120
        while url is None and time.monotonic() < deadline and proc.poll() is None:
            found = LISTENING.search(log_path.read_text())
            url = found.group(1) if found else None
            time.sleep(0.1)
        assert url is not None, f"serve did not start from the image's files:\n{log_path.read_text()[-3000:]}"
        with urllib.request.urlopen(f"{url}/readyz", timeout=30) as response:
            assert response.status == 200  # the shipped model came with the package's data
        # The command ran from the venv's own copy, not from this checkout.
        where = subprocess.run([str(python), "-c", "import cli.main, service.app; print(cli.main.__file__)"],
                               cwd=tmp_path, env=env, capture_output=True, text=True, check=True).stdout
        assert where.startswith(purelib)
    finally:
        stop_server(proc, 20)


@pytest.mark.parametrize("line, expected", [
    ("COPY pyproject.toml README.md ./", (["pyproject.toml", "README.md"], "/src")),
    ("COPY cli cli", (["cli"], "/src/cli")),
])
def test_copy_lines_are_read_as_docker_reads_them(line, expected):
    _, copies = build_stage_copies(f"FROM x AS build\nWORKDIR /src\n{line}\nCOPY ${{W}}/ /wheels/\n")
    assert copies == [expected]
