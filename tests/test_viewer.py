"""The viewer page in a real headless Chromium against a real server.

The page is loaded with ?scene=...&left=...&steps=N: it creates the worlds through the API,
steps them, draws them, and writes what it drew into a probe element. Chromium dumps the DOM
and a screenshot in one run; the test then asks the API where the boxes are and checks that
the screenshot has box-coloured pixels at exactly those places, and background elsewhere.
"""
import json
import re
import shutil
import subprocess
import urllib.request

import pytest
from PIL import Image

from conftest import IN_CI
from bench.launcher import start_server

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
BOX_FILL = (0xFF, 0xB7, 0x4D)     # dynamic boxes in the page's canvas
BACKGROUND = (0xF4, 0xF6, 0xF8)   # the canvas background

pytestmark = pytest.mark.skipif(
    CHROMIUM is None and not IN_CI,
    reason="Chromium is not installed (apt-get install chromium); .ci/run installs it",
)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("viewer")
    proc, url = start_server(tmp / "data", tmp / "server.log")
    yield url
    proc.terminate()
    proc.wait(timeout=30)


def render(url, tmp_path):
    """(probe JSON, screenshot) of the page at `url` after its scripts have run."""
    shot = tmp_path / "shot.png"
    result = subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1200,900", "--hide-scrollbars",
         "--virtual-time-budget=20000", "--dump-dom", f"--screenshot={shot}", url],
        capture_output=True, text=True, timeout=120)
    found = re.search(r'<pre id="probe"[^>]*>(.*?)</pre>', result.stdout, re.S)
    assert found and found.group(1), f"the page wrote no probe; stderr:\n{result.stderr[-2000:]}"
    return json.loads(found.group(1).replace("&quot;", '"')), Image.open(shot).convert("RGB")


def api(url):
    with urllib.request.urlopen(url, timeout=30) as response:
        return json.loads(response.read())


def close(colour, expected, tolerance=12):
    return all(abs(a - b) <= tolerance for a, b in zip(colour, expected))


def test_page_is_served(server):
    with urllib.request.urlopen(server + "/", timeout=30) as response:
        body = response.read().decode()
    assert response.headers["content-type"].startswith("text/html")
    assert "<canvas" in body and 'id="probe"' in body
    assert "http://" not in body.replace(server, "") and "https://" not in body  # no external network


def test_canvas_draws_the_boxes_where_the_api_says(server, tmp_path):
    probe, shot = render(f"{server}/?scene=pyramid_11&left=analytic&right=hybrid&steps=30", tmp_path)
    assert [p["solver"] for p in probe] == ["analytic", "hybrid"]
    spec = api(f"{server}/v1/scenes/pyramid_11")
    for pane in probe:
        world = api(f"{server}/v1/worlds/{pane['world_id']}")
        assert world["step"] == pane["step"] == 30
        left, top = pane["canvas"]["left"], pane["canvas"]["top"]
        ox, oy = pane["origin"]
        scale = pane["scale"]
        hits = 0
        for body, (x, y) in zip(spec["bodies"], world["state"]["position"]):
            if body["mass"] is None:
                continue
            px, py = left + ox + scale * x, top + oy - scale * y
            assert close(shot.getpixel((round(px), round(py))), BOX_FILL), \
                f"{pane['solver']}: no box drawn at ({x:.2f}, {y:.2f}) -> pixel ({px:.0f}, {py:.0f})"
            hits += 1
        assert hits == 66
        # Well above the pyramid's top (20.75 m) there is nothing but background.
        px, py = left + ox, top + oy - scale * 23.5
        assert close(shot.getpixel((round(px), round(py))), BACKGROUND)
    assert probe[0]["contacts"] > 0 and probe[1]["contacts"] > 0


def test_a_certified_pair_of_worlds_shows_its_passes(server, tmp_path):
    probe, _ = render(f"{server}/?scene=bomb_stack&left=analytic&right=hybrid&steps=40&certify=1", tmp_path)
    for pane in probe:
        world = api(f"{server}/v1/worlds/{pane['world_id']}")
        assert world["scene"].startswith("inline:") and world["step"] == 40
        assert "passes/step" in pane["readout"] and "uncertified 0" in pane["readout"]


def test_step_reports_contact_points_and_who_solved_them(server):
    request = urllib.request.Request(
        f"{server}/v1/worlds", data=json.dumps({"scene": "bomb_box", "solver": "hybrid"}).encode(),
        headers={"content-type": "application/json"}, method="POST")
    with urllib.request.urlopen(request, timeout=30) as response:
        world = json.loads(response.read())
    step = urllib.request.Request(
        f"{server}/v1/worlds/{world['world_id']}/step",
        data=json.dumps({"steps": 5, "include_contacts": True}).encode(),
        headers={"content-type": "application/json"}, method="POST")
    with urllib.request.urlopen(step, timeout=30) as response:
        out = json.loads(response.read())
    points = out["contact_points"]
    assert len(points) == out["contacts"] > 0
    kinds = {p["kind"] for p in points}
    assert kinds <= {"learned", "converged", "deferred"}
    for kind in ("learned", "converged"):
        # The last step's points of a kind exist exactly when the last step kept answers of it.
        assert any(p["kind"] == kind for p in points) <= (out["stats"][kind] > 0)
