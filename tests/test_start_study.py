"""The learned-start study counts real passes: perfect starts save them, the K-pass state is what the network sees."""
import numpy as np

from bench import start_study
from engine.catalog import scene_dict
from learner.features import FeatureSpec

SPEC = FeatureSpec(k_iterations=4, **start_study.SPEC)


def test_starts_closer_to_the_converged_answer_take_fewer_passes():
    data = scene_dict("bomb_stack", {"x": 0.9})
    rows = start_study.record(data, 75, SPEC)
    assert rows, "the bomb's impact leaves islands uncertified after 4 passes"
    stacked = start_study.stack_rows(rows)
    settings = start_study.Settings(hidden=(8,), epochs=1)
    packed = start_study.train(stacked, 10.0 / 60.0, settings)
    out = start_study.evaluate(data, "bomb_stack", 75, SPEC, packed)
    asked = [r for r in out if "learned" in r]
    assert asked and all(r["ratio_k"] >= 1.0 for r in asked)
    hard = [r for r in asked if r["k"] >= 10]
    assert hard
    # The converged answer itself needs next to no passes; 90 % of the way, fewer than none of it.
    assert np.mean([r["oracle 0.99"] for r in hard]) < np.mean([r["oracle 0.5"] for r in hard]) < np.mean(
        [r["k"] for r in hard])
    table = start_study.summarise([dict(r, k_passes=4) for r in out], cost=2.0, gates=(1e9,))
    row = next(e for e in table if e["phase"] == "all")
    assert row["K"] == sum(r["arbiters"] * (4 + r["k"]) for r in out)
    # A gate no island reaches never calls the network: the learned start is then K and the passes.
    assert row["learned, gate 1e+09"] == row["K"]
