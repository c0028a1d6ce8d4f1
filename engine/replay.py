"""A scene's trajectory as impulse-scene/1, one frame per step (`hybrid-impulse replay` writes it)."""
from engine.progress import progress
from engine.world import World


def frame(world, stats):
    out = {"step": world.step_count, "contacts": world.contact_count}
    out.update(world.state())
    for key in ("learned", "converged", "deferred", "passes", "uncertified"):
        if key in stats:
            out[key] = stats[key]
    return out


def replay(scene, steps, solver=None, show_progress=False):
    """(scene mapping with frames) after running `steps` steps."""
    world = World(scene, solver=solver)
    frames = []
    for _ in progress(range(steps), desc=scene.name, enabled=show_progress):
        stats = world.step()
        frames.append(frame(world, stats))
    data = scene.to_dict()
    data["steps"] = steps
    data["frames"] = frames
    return data
