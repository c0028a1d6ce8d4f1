"""The whole online loop on a small case: defer an unseen family, buffer it, retrain, promote.

The unseen family is scenario 2 (the bomb and the stack) with every friction at 0.7 (the
default model saw 0.2 only).
Its converged contacts are kept by the certificate whatever the model knows; the rest fall
outside the model's domain, fill the buffer first, and after one retraining are inside it.
"""
import pytest

from engine import World
from learner.buffer import DeferralBuffer
from bench.teacher_forcing import merge_teacher_forced, summarise_teacher_forced, teacher_forced
from learner.registry import ModelRegistry
from learner.retrain import retrain
from learner.factory import make_solver
from learner_helpers import grippy_launch

TRAIN_X = (-4.0, -2.5, -1.0, 0.5, 2.0, 3.5)
HELDOUT_X = (-3.25, 1.25, 2.75)
STEPS = 150
# The default base data (cached after the first retrain) and a short training run.
QUICK = {"max_epochs": 8, "patience": 3}
FRACTION = 1.0


def deferral_and_precision(model, xs):
    """Teacher-forced hybrid measures (METRICS.md §1) over held-out launches of the family."""
    total = {}
    for x in xs:
        scene = grippy_launch("bomb_stack", x)
        merge_teacher_forced(total, teacher_forced(scene, {"hybrid": make_solver("hybrid", scene, model)}, STEPS))
    return summarise_teacher_forced(total)["hybrid"]


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    root = tmp_path_factory.mktemp("online")
    registry = ModelRegistry(root / "registry")
    default = registry.ensure_default()
    buffer = DeferralBuffer(root / "buffer.sqlite")
    before = deferral_and_precision(registry.load(), HELDOUT_X)
    model = registry.load()
    for x in TRAIN_X:
        scene = grippy_launch("bomb_stack", x)
        solver = make_solver("hybrid", scene, model, buffer, "grippy_bomb_stack")
        World(scene, solver=solver).step(STEPS)
        solver.flush()
    filled = buffer.summary()
    result = retrain(registry, buffer, seed=0, config=QUICK, launch_fraction=FRACTION)
    return {"registry": registry, "buffer": buffer, "default": default, "before": before,
            "filled": filled, "result": result}


def test_an_unseen_family_is_deferred_and_fills_the_buffer(loop):
    before = loop["before"]
    reasons = before["hybrid"]["deferral_reasons"]
    assert reasons["out_of_domain"] > 0 and reasons["out_of_domain"] >= 0.5 * sum(reasons.values())
    assert before["hybrid"]["acceptance_precision"] >= 0.99
    filled = loop["filled"]
    assert filled["size"] > 20
    assert set(filled["by_scene"]) == {"grippy_bomb_stack"}
    # Out-of-domain cases come first within the budget.
    assert filled["by_reason"].get("out_of_domain", 0) > 0.5 * filled["size"]


def test_one_retraining_brings_the_family_into_the_domain(loop):
    result, registry = loop["result"], loop["registry"]
    assert result["state"] == "succeeded", result["metrics"]["reasons"]
    judged = result["metrics"]
    assert judged["challenger"]["buffer"]["useful_rate"] > judged["champion"]["buffer"]["useful_rate"]
    assert registry.active_version() == result["model_version"] != loop["default"]
    model = registry.load()
    after = deferral_and_precision(model, HELDOUT_X)
    before = loop["before"]["hybrid"]
    assert after["hybrid"]["deferral_reasons"]["out_of_domain"] < 0.5 * before["deferral_reasons"]["out_of_domain"]
    assert after["hybrid"]["deferral_rate"] <= before["deferral_rate"] + 0.01
    assert after["hybrid"]["acceptance_precision"] >= 0.99
    # The old version is kept for rollback.
    assert loop["default"] in [v["version"] for v in registry.versions()]


def test_a_worse_challenger_is_rejected_and_the_current_model_stays(loop):
    registry, buffer = loop["registry"], loop["buffer"]
    active = registry.active_version()
    # From scratch with lr 0: the challenger is its random initialisation.
    result = retrain(registry, buffer, seed=1, config={"max_epochs": 1, "lr": 0.0}, launch_fraction=FRACTION,
                     from_scratch=True)
    assert result["state"] == "rejected"
    assert any(reason.startswith(("not better", "worse")) for reason in result["metrics"]["reasons"])
    assert registry.active_version() == active != result["model_version"]


def test_a_crash_mid_training_leaves_model_and_buffer_intact(loop):
    registry, buffer = loop["registry"], loop["buffer"]
    active, versions, size = registry.active_version(), registry.versions(), buffer.size()

    def crash(fraction, message):
        if message.startswith("epoch 2"):
            raise RuntimeError("simulated crash")

    with pytest.raises(RuntimeError, match="simulated crash"):
        retrain(registry, buffer, seed=2, config=QUICK, progress=crash, launch_fraction=FRACTION)
    assert registry.active_version() == active
    assert registry.versions() == versions
    assert buffer.size() == size and buffer.summary() == buffer.summary()
    assert registry.load() is not None


def test_an_activation_made_while_a_retrain_runs_wins(loop, monkeypatch):
    import learner.retrain

    registry, buffer = loop["registry"], loop["buffer"]
    started_from = registry.active_version()
    # The challenger would be promoted: only the compare-and-set stands in its way.
    monkeypatch.setattr(learner.retrain, "promotion", lambda *args: (True, []))

    def operator(fraction, message):
        if message == "judging":  # the operator rolls back while the challenger is judged
            registry.activate(loop["default"])

    result = retrain(registry, buffer, seed=3, config=QUICK, progress=operator, launch_fraction=FRACTION)
    assert started_from != loop["default"]
    assert result["state"] == "superseded"
    assert registry.active_version() == loop["default"] != result["model_version"]
    registry.activate(started_from)
