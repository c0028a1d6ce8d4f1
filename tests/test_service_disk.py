"""A full or read-only data directory, over a real server process on a small tmpfs.

The data directory is a tmpfs of a few MiB (mounting one needs root; the tests skip without
it). Filling it makes the buffer's commits fail: the step answers 503 `buffer_unavailable`
with the step the world reached, the world is where the answer says, and once space returns
the kept cases are written: the buffer then holds exactly what a run on a healthy disk holds.
"""
import errno
import os
import subprocess
import sys
from contextlib import contextmanager

import httpx
import pytest

from engine import World, load_scene
from server_process import running_server
from bench.launcher import ROOT

pytest.importorskip("learner.buffer", reason="needs the learner's DeferralBuffer")
from learner.buffer import DeferralBuffer  # noqa: E402
from learner.registry import ModelRegistry  # noqa: E402
from learner.factory import make_solver  # noqa: E402

SCENE = "bomb_stack"
OTHER_SCENE = "bomb_pyramid"
STEPS = 20


@contextmanager
def tmpfs(path, size="8m"):
    path.mkdir(parents=True, exist_ok=True)
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({mounted.stderr.strip() or 'not root'})")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def fill(directory):
    """Write a file until the filesystem is full; returns its path."""
    filler = directory / "filler"
    with open(filler, "wb") as fh:
        block = b"\0" * 65536
        try:
            while True:
                fh.write(block)
                fh.flush()
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
        try:
            os.fsync(fh.fileno())
        except OSError:
            pass
    return filler


def direct_buffer_summary(models_dir, path, runs):
    """The buffer worlds on a healthy disk fill with the same scenes, model and steps, written in
    the same order ((scene, steps) after another: a case one world wrote first is not stored again)
    and flushed after every STEPS steps, as the server's requests do (a world's budget picks its
    cases when they are flushed)."""
    registry = ModelRegistry(models_dir)
    buffer = DeferralBuffer(path)
    try:
        for name, steps in runs:
            scene = load_scene(name)
            world = World(scene, solver=make_solver("hybrid", scene, model=registry.load(), buffer=buffer,
                                                    scene_label=name))
            for _ in range(steps // STEPS):
                world.step(STEPS)
                world.solver.flush()
        return buffer.summary()
    finally:
        buffer.close()


def test_full_disk_is_a_503_with_the_world_consistent_and_nothing_lost(tmp_path):
    with tmpfs(tmp_path / "disk") as disk:
        data = disk / "data"
        with running_server(data, tmp_path / "server.log") as (_, url):
            with httpx.Client(base_url=url, timeout=60) as http:
                world = http.post("/v1/worlds", json={"scene": SCENE, "solver": "hybrid"}).json()
                step_url = f"/v1/worlds/{world['world_id']}/step"
                first = http.post(step_url, json={"steps": STEPS})
                assert first.status_code == 200 and first.json()["stats"]["deferred"] > 0
                filler = fill(disk)
                refused = None
                for _ in range(30):  # SQLite may still fit a few commits into pages it holds
                    r = http.post(step_url, json={"steps": STEPS})
                    if r.status_code != 200:
                        refused = r
                        break
                assert refused is not None, "the buffer never ran out of space"
                assert refused.status_code == 503, refused.text
                body = refused.json()
                assert body["error"] == "buffer_unavailable" and body["steps_done"] == STEPS
                reached = body["step"]
                assert http.get(f"/v1/worlds/{world['world_id']}").json()["step"] == reached
                # Still full: the kept cases are tried first, and the world does not move.
                again = http.post(step_url, json={"steps": STEPS})
                assert again.status_code == 503 and again.json()["steps_done"] == 0
                assert again.json()["step"] == reached
                assert http.get("/healthz").status_code == 200
                assert http.get("/v1/learner/buffer").status_code == 200
                # A world deleted while its cases wait: they are written by a later request.
                other = http.post("/v1/worlds", json={"scene": OTHER_SCENE, "solver": "hybrid"}).json()
                lost = http.post(f"/v1/worlds/{other['world_id']}/step", json={"steps": STEPS})
                assert lost.status_code == 503 and lost.json()["steps_done"] == STEPS
                assert http.delete(f"/v1/worlds/{other['world_id']}").status_code == 204
                filler.unlink()
                after = http.post(step_url, json={"steps": STEPS})
                assert after.status_code == 200, after.text
                assert after.json()["step"] == reached + STEPS
                stored = http.get("/v1/learner/buffer").json()
        # The server wrote the first world's cases (its kept ones, then its new steps), then the
        # deleted world's.
        expected = direct_buffer_summary(data / "models", tmp_path / "direct.sqlite3",
                                         [(SCENE, reached + STEPS), (OTHER_SCENE, STEPS)])
    assert {key: stored[key] for key in expected} == expected and stored["size"] > 0
    assert set(stored["by_scene"]) == {SCENE, OTHER_SCENE}
    assert "Traceback" not in (tmp_path / "server.log").read_text()


def test_read_only_data_dir_at_start_up_is_a_clear_message(tmp_path):
    with tmpfs(tmp_path / "disk", size="1m") as disk:
        subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
        done = subprocess.run([sys.executable, "-m", "cli.main", "serve", "--port", "0", "--data-dir",
                               str(disk / "data")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "data directory" in done.stderr and "not writable" in done.stderr and "--data-dir" in done.stderr
    assert "Traceback" not in done.stderr + done.stdout
