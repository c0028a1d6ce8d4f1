"""Retraining: a challenger from the base data plus the buffer, promoted only if it is better
(docs/DESIGN.md, retraining)."""
import hashlib
import json

import numpy as np

from learner.datagen import generate
from learner.dataset import load_dataset
from learner.metrics import gate_report
from learner.train import ROW_KEYS, dataset_rows, train_ensemble

# Promotion: the challenger's useful rate (accepted and correct / all) on held-out buffer
# cases must beat the champion's; on held-out base launches it may trail by at most
# BASE_SLACK (noise of a small held-out set); its acceptance precision on both may fall at
# most PRECISION_SLACK below the target (or below the champion's own, if that is lower).
BASE_SLACK = 0.01
PRECISION_SLACK = 0.005
BUFFER_HELDOUT, BUFFER_VAL = 20, 10  # percent of buffer cases, by id


def _buffer_split(ids):
    """0 train / 1 val / 2 held out, fixed per case id."""
    bucket = (ids * 2654435761) % 100
    return np.where(bucket < BUFFER_HELDOUT, 2, np.where(bucket < BUFFER_HELDOUT + BUFFER_VAL, 1, 0))


def _buffer_rows(cases, index):
    rows = {key: cases[key][index] for key in ("features", "pk", "scale", "m_eff", "count", "friction", "g_dt")}
    rows["p_ref"] = cases["label"][index]
    return rows


def _merge(a, b):
    return {key: np.concatenate([a[key], b[key]]) for key in ROW_KEYS}


def base_dataset(registry, champion, launch_fraction=1.0, show_progress=False):
    """The champion's base data, regenerated from its recipe once and cached in the registry."""
    recipe = champion.info["data"]["recipe"]
    key = hashlib.sha256(json.dumps([recipe, champion.spec.to_dict(), launch_fraction],
                                    sort_keys=True).encode()).hexdigest()[:16]
    path = registry.root / "base_data" / key
    if not path.exists():
        data = generate(recipe, champion.spec, launch_fraction=launch_fraction, show_progress=show_progress)
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            data.save(path)
        except FileExistsError:
            pass  # another retrain cached it first
    return load_dataset(path)


def gate_metrics(model, rows):
    if rows["features"].shape[0] == 0:
        return {"arbiters": 0, "accepted": 0, "acceptance_precision": None, "deferral_rate": None,
                "useful_rate": None, "deferral_reasons": {}}
    return {**gate_report(model, rows), "arbiters": int(rows["features"].shape[0])}


def promotion(champion, challenger, target):
    """(promote?, reasons) from gate_metrics of both models on 'base' and 'buffer'."""
    why = []
    cb, nb = champion["buffer"], challenger["buffer"]
    if not nb["arbiters"]:
        why.append("no held-out buffer cases to judge on")
    elif (nb["useful_rate"] or 0.0) <= (cb["useful_rate"] or 0.0):
        why.append(f"not better on the buffer: useful rate {nb['useful_rate']:.3f} vs {cb['useful_rate'] or 0.0:.3f}")
    cbase, nbase = champion["base"], challenger["base"]
    if nbase["arbiters"] and (nbase["useful_rate"] or 0.0) < (cbase["useful_rate"] or 0.0) - BASE_SLACK:
        why.append(f"worse on the base launches: useful rate {nbase['useful_rate']:.3f} vs {cbase['useful_rate']:.3f}")
    for part in ("base", "buffer"):
        mine, theirs = challenger[part], champion[part]
        floor = min(target, theirs["acceptance_precision"] or target) - PRECISION_SLACK
        if mine["accepted"] and mine["acceptance_precision"] < floor:
            why.append(f"precision on {part} {mine['acceptance_precision']:.4f} below {floor:.4f}")
    return not why, why


# Retraining fine-tunes: fewer epochs than training from scratch.
RETRAIN_CONFIG = {"max_epochs": 15, "patience": 3}


def retrain(registry, buffer, *, seed=0, progress=None, config=None, launch_fraction=1.0, from_scratch=False):
    """Train, judge and maybe promote a challenger (docs/DESIGN.md, retraining).

    `progress(fraction, message)` is called as it goes. `config` overrides the training
    configuration (learner.train.CONFIG, then RETRAIN_CONFIG); `launch_fraction` thins the
    regenerated base data; `from_scratch` trains a fresh network instead of fine-tuning.
    """
    def report(fraction, message):
        if progress is not None:
            progress(fraction, message)

    champion_version = registry.ensure_default()  # the active version (the shipped default if none was)
    champion = registry.load(champion_version)
    if champion is None:
        raise RuntimeError("no model to retrain from: the registry is empty and no default ships")
    report(0.0, "base data")
    base = base_dataset(registry, champion, launch_fraction)
    split_seed = champion.info["data"].get("split_seed", 0)
    base_rows = {name: dataset_rows(base, base.rows(name, split_seed)) for name in ("train", "val", "test")}

    report(0.1, "buffer")
    cases = buffer.load(champion.method, champion.spec.key)
    # Only cases of worlds inside the champion's scene-wide domain (same g * dt) are comparable.
    domain = champion.info["domain"]
    same_world = np.isclose(cases["g_dt"], np.hypot(*domain["gravity"]) * domain["dt"], rtol=1e-9)
    cases = {key: value[same_world] for key, value in cases.items()}
    part = _buffer_split(cases["id"])
    buffer_rows = {name: _buffer_rows(cases, np.flatnonzero(part == i)) for i, name in enumerate(("train", "val", "test"))}

    report(0.15, "training")
    train_config = {**champion.info["training"]["config"], **({} if from_scratch else RETRAIN_CONFIG),
                    **(config or {})}
    challenger = train_ensemble(
        _merge(base_rows["train"], buffer_rows["train"]), _merge(base_rows["val"], buffer_rows["val"]),
        champion.spec, train_config, seed=seed,
        progress=(lambda f, m: report(0.15 + 0.75 * f, m)), show_progress=False,
        info={"data": {**champion.info["data"], "buffer_cases": int(len(cases["id"])),
                       "buffer_train": int((part == 0).sum())},
              "parent": champion.version, "origin": "retrain"},
        init=None if from_scratch else champion,
        world={"method": champion.method, **{k: domain[k] for k in ("dt", "gravity", "iterations")}})

    report(0.9, "judging")
    judged = {name: {"base": gate_metrics(model, base_rows["test"]), "buffer": gate_metrics(model, buffer_rows["test"])}
              for name, model in (("champion", champion), ("challenger", challenger))}
    promote, why = promotion(judged["champion"], judged["challenger"], challenger.target_precision)
    metrics = {**judged, "promoted": promote, "reasons": why, "champion_version": champion.version}
    challenger.info["metrics"] = {"retrain": metrics}
    version = registry.register(challenger)
    state = "rejected"
    if promote:
        state = "succeeded" if registry.activate(version, expected=champion_version) else "superseded"
    report(1.0, {"succeeded": "promoted"}.get(state, state))
    return {"state": state, "metrics": metrics, "model_version": version}
