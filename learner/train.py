"""Train a model ensemble (`hybrid-impulse train`): the loop, early stopping, the loss curve
(docs/DESIGN.md, the learned solve)."""
import numpy as np
import torch

from engine.progress import progress as progress_bar
from learner import gate
from learner.features import FeatureSpec, tolerance
from learner.metrics import correct, report_by_family, rows_subset
from learner.model import FORMAT, EnsembleModel

CONFIG = {
    "members": 5,
    "hidden": [24, 24],
    "activation": "tanh",
    "lr": 3e-3,
    "batch": 256,
    "max_epochs": 40,
    "patience": 5,
    "max_train_rows": 60_000,
    "target_precision": 0.99,
    # The gate is calibrated to be right within this fraction of the METRICS.md tolerance: a
    # prediction at the edge of the tolerance, repeated every step, drifts past the chaos
    # envelope in rollouts (1.0: the tolerance itself).
    "gate_tolerance": 1.0,
    # Largest ensemble spread as a velocity (m/s) the gate accepts: at impacts 5 % of the
    # impulse is a velocity error that shows in every rollout (None: no cap).
    "velocity_cap": 0.003,
    # Defer an arbiter that shares a dynamic body with a deferred one (learner/impulses.py).
    "defer_neighbours": True,
}
ROW_KEYS = ("features", "pk", "p_ref", "scale", "m_eff", "count", "friction", "g_dt")


def _tensor(x):
    return torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float64)


class TorchEnsemble(torch.nn.Module):
    def __init__(self, n_in, hidden, members, activation, generator):
        super().__init__()
        sizes = [n_in] + list(hidden) + [4]
        self.weights = torch.nn.ParameterList()
        self.biases = torch.nn.ParameterList()
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            bound = 1.0 / np.sqrt(a)
            w = (torch.rand(members, a, b, generator=generator, dtype=torch.float64) * 2 - 1) * bound
            if i == len(sizes) - 2:
                w = w * 0.1  # start near "no correction": the K-iteration answer
            self.weights.append(torch.nn.Parameter(w))
            self.biases.append(torch.nn.Parameter(torch.zeros(members, b, dtype=torch.float64)))
        self.act = {"tanh": torch.tanh, "relu": torch.relu,
                    "softsign": torch.nn.functional.softsign}[activation]

    def forward(self, x):
        """x (members, B, F) -> (members, B, 4)."""
        h = x
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.bmm(h, w) + b[:, None, :]
            if i < last:
                h = self.act(h)
        return h


def tolerance_loss(out, y, scale, inv_tol, mask):
    """Mean over members and rows of log(1 + (||(out - y) * s|| / tol)^2)."""
    diff = (out - y) * mask * scale[..., None]
    e2 = (diff * diff).sum(dim=-1) * inv_tol * inv_tol
    return torch.log1p(e2).mean()


def _prepare(rows, x_mean, x_std):
    x = _tensor((rows["features"] - x_mean) / x_std)
    y = _tensor((rows["p_ref"] - rows["pk"]) / rows["scale"][:, None])
    inv_tol = _tensor(1.0 / tolerance(rows["p_ref"], rows["m_eff"], rows["g_dt"]))
    return x, y, _tensor(rows["scale"]), inv_tol, _tensor(gate.slot_mask(rows["count"]))


# The catalog's scenes, for rows that do not say what world they came from.
DEFAULT_WORLD = {"method": "box2d-lite", "dt": 1.0 / 60.0, "gravity": [0.0, -10.0], "iterations": 10}


def train_ensemble(train_rows, val_rows, spec, config=None, seed=0, progress=None, show_progress=True,
                   info=None, init=None, world=None):
    """An EnsembleModel trained on row dicts (ROW_KEYS), calibrated on the validation rows.

    `world`: the method, dt, gravity and iterations the rows were recorded with (the model's
    scene-wide domain). `init`: a model of the same architecture to start from (its weights and standardisation),
    so a retrain fine-tunes the champion instead of starting over.
    `progress(fraction, message)` is called after every epoch; an exception it raises aborts
    the run (nothing is written: the caller decides where a model goes).
    """
    config = {**CONFIG, **(config or {})}
    torch.set_num_threads(1)  # METRICS.md §4, and reproducible sums
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    n_train = train_rows["features"].shape[0]
    if n_train == 0 or val_rows["features"].shape[0] == 0:
        raise ValueError("training needs rows in both the training and the validation split")
    if n_train > config["max_train_rows"]:
        keep = np.sort(rng.choice(n_train, config["max_train_rows"], replace=False))
        train_rows = rows_subset(train_rows, keep)
        n_train = keep.size

    if init is not None:
        x_mean, x_std = init.x_mean.copy(), 1.0 / init.x_inv_std
        config.update(members=init.members, hidden=[w.shape[2] for w in init.weights[:-1]],
                      activation=init.info["architecture"]["activation"])
    else:
        x_mean = train_rows["features"].mean(axis=0)
        x_std = train_rows["features"].std(axis=0)
        x_std = np.where(x_std > 1e-9, x_std, 1.0)
    tx, ty, ts, tinv, tmask = _prepare(train_rows, x_mean, x_std)
    vx, vy, vs, vinv, vmask = _prepare(val_rows, x_mean, x_std)
    members = config["members"]
    net = TorchEnsemble(spec.size, config["hidden"], members, config["activation"], generator)
    if init is not None:
        with torch.no_grad():
            for p, value in zip(net.parameters(), init.weights + init.biases):  # weights, then biases
                p.copy_(_tensor(value))
    optimiser = torch.optim.Adam(net.parameters(), lr=config["lr"])

    def val_loss():
        with torch.no_grad():
            out = net(vx.expand(members, -1, -1))
            return float(tolerance_loss(out, vy[None], vs[None], vinv[None], vmask[None]))

    curve = [{"epoch": 0, "train": None, "val": val_loss()}]
    best = (curve[0]["val"], 0, [p.detach().clone() for p in net.parameters()])
    batch = config["batch"]
    bar = progress_bar(range(1, config["max_epochs"] + 1), desc="train", enabled=show_progress)
    stopped_early = False
    for epoch in bar:
        # Each member sees its own shuffle of the rows.
        order = torch.stack([torch.randperm(n_train, generator=generator) for _ in range(members)])
        total = 0.0
        batches = 0
        for start in range(0, n_train, batch):
            idx = order[:, start:start + batch]
            out = net(tx[idx])
            loss = tolerance_loss(out, ty[idx], ts[idx], tinv[idx], tmask[idx])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += loss.item()
            batches += 1
        v = val_loss()
        curve.append({"epoch": epoch, "train": total / batches, "val": v})
        if hasattr(bar, "set_postfix"):
            bar.set_postfix(train=f"{total / batches:.4f}", val=f"{v:.4f}")
        if progress is not None:
            progress(epoch / config["max_epochs"], f"epoch {epoch}: train {total / batches:.4f} val {v:.4f}")
        if v < best[0]:
            best = (v, epoch, [p.detach().clone() for p in net.parameters()])
        elif epoch - best[1] >= config["patience"]:
            stopped_early = True
            break
    with torch.no_grad():
        for p, saved in zip(net.parameters(), best[2]):
            p.copy_(saved)

    weights = [w.detach().numpy().copy() for w in net.weights]
    biases = [b.detach().numpy().copy() for b in net.biases]
    lo, hi = gate.domain_bounds(train_rows["features"])
    world = world or DEFAULT_WORLD
    model_info = {
        "format": FORMAT,
        "method": world["method"],
        "features": spec.to_dict(),
        "feature_names": spec.names,
        "architecture": {"members": members, "hidden": list(config["hidden"]), "activation": config["activation"],
                         "output": "correction to the K-iteration impulses, in tolerance scales"},
        "standardisation": {"mean": x_mean.tolist(), "std": x_std.tolist()},
        "domain": {"lo": lo.tolist(), "hi": hi.tolist(), "dt": world["dt"], "gravity": list(world["gravity"]),
                   "iterations": world["iterations"], "margin": gate.DOMAIN_MARGIN},
        "gate": {"threshold": 0.0, "target_precision": config["target_precision"],
                 "tolerance_fraction": config["gate_tolerance"],
                 "velocity_cap": config["velocity_cap"], "defer_neighbours": config["defer_neighbours"]},
        "training": {"seed": seed, "config": config, "rows": int(n_train), "curve": curve,
                     "best_epoch": best[1], "stopped_early": stopped_early,
                     "initialised_from": init.version if init is not None else None},
        "float32": True,
    }
    model_info.update(info or {})
    model = EnsembleModel(weights, biases, model_info)
    calibrate_gate(model, val_rows)
    return model


def calibrate_gate(model, rows):
    """Set the uncertainty threshold from validation rows to reach the target precision."""
    codes, predicted, uncertainty = gate.decide(model, rows["features"], rows["pk"], rows["scale"],
                                                rows["m_eff"], rows["count"], rows["friction"],
                                                rows["g_dt"], threshold=np.inf)
    fraction = model.info["gate"].get("tolerance_fraction", 1.0)
    ok = correct(predicted, rows["p_ref"], rows["m_eff"], rows["g_dt"], fraction)
    eligible = codes == gate.ACCEPTED
    threshold, accepted, precision = gate.calibrate(uncertainty, ok, eligible, model.target_precision)
    model.info["gate"].update({"threshold": threshold, "calibration": {
        "rows": int(len(ok)), "eligible": int(eligible.sum()), "accepted_of_eligible": accepted,
        "precision": precision}})


def dataset_rows(data, index):
    return {key: data[key][index] for key in ROW_KEYS + ("warm",)}


def train_on_dataset(data, config=None, seed=0, progress=None, show_progress=True, spec=None, info=None):
    """Train on a Dataset's train split, calibrate on val, measure on test (by family).

    `spec` and `info` (the model's data description) default to the box2d-lite dataset's."""
    if spec is None:
        spec = FeatureSpec.from_dict(data.manifest["features"])
    if info is None:
        info = {"data": {"recipe": data.manifest["recipe"], "launch_fraction": data.manifest.get("launch_fraction", 1.0),
                         "rows": len(data), "launches": len(data.manifest["launches"]),
                         "split_seed": seed, "created": data.manifest.get("created")}}
    train_idx, val_idx, test_idx = (data.rows(s, seed) for s in ("train", "val", "test"))
    model = train_ensemble(dataset_rows(data, train_idx), dataset_rows(data, val_idx), spec, config, seed,
                           progress, show_progress, info, world=data.manifest.get("world"))
    families = data.families()
    model.info["metrics"] = {"test_rows": report_by_family(model, dataset_rows(data, test_idx), families[test_idx])}
    return model


def print_curve(model):
    training = model.info["training"]
    print(f"loss curve (log(1 + (err/tol)^2), best epoch {training['best_epoch']}"
          f"{', stopped early' if training['stopped_early'] else ''}):")
    for point in training["curve"]:
        train = "-" if point["train"] is None else f"{point['train']:.4f}"
        print(f"  epoch {point['epoch']:3d}  train {train:>8}  val {point['val']:.4f}")


def print_summary(model):
    gate_info = model.info["gate"]
    print(f"gate threshold {gate_info['threshold']:.4g} for target precision {gate_info['target_precision']}"
          f" (validation: {gate_info['calibration']})")
    for family, report in model.info.get("metrics", {}).get("test_rows", {}).items():
        rates = {k: round(v, 3) for k, v in report.get("prediction_rate", {}).items()}
        hybrid = report.get("hybrid", {})
        print(f"  {family:<13} rows {report['arbiters']:6d}  rate {rates}  hybrid precision "
              f"{hybrid.get('acceptance_precision')} deferral {hybrid.get('deferral_rate')}")
