"""Findings of the seeded robustness audit (docs/notes/2026-12-17-session-12-robustness.md): each
test is an input that a scene's validation lets through and that once hung, crashed or corrupted
something, checked against the real engine or the real app."""
import subprocess
import sys
import textwrap

import pytest

from conftest import ROOT

# Far longer than any of these steps take (well under a second once compiled), so only a step
# that does not end can run into it.
HANG_LIMIT_S = 240


def run_child(code):
    """Run `code` in a fresh interpreter at the repository root; (returncode, stdout)."""
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT, capture_output=True, text=True,
                          timeout=HANG_LIMIT_S)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_a_soft_step_body_moving_millions_of_thicknesses_ends_its_step():
    # A blown-up state moves bodies at absurd speeds; soft-step's sweep sampled such a body's
    # path once per half thickness against every body near it (here 10^12 samples), so the step
    # never ended. The step must end, and leave the body where it moved.
    out = run_child("""
        from engine import World
        from engine.scene import scene_from_dict
        doc = {"bodies": [{"size": [0.01, 0.01], "mass": 1, "velocity": [1e12, 1e12]},
                          {"size": [1, 1], "mass": None, "position": [10, 12]}],
               "gravity": [0, 0], "solver": {"method": "soft-step", "speed_margin": False}}
        world = World(scene_from_dict(doc))
        world.step()
        print(world.pos[0, 0], world.pos[0, 1])
    """)
    x, y = map(float, out.split())
    assert x == y == pytest.approx(1e12 / 60.0, rel=1e-12)
