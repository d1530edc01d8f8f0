"""Evaluating a world model on recorded fillings (§6.1, Fig. 11–12).

Prediction horizons h = 1, 10 and T: after a warm-up on the first WARMUP true observations,
the model predicts h steps ahead from its own predictions and the recorded commands, then is
given the next true observation. A fourth, "dream", is h = T after the dream's own priming
(the first 10 % of the filling, §4.3.2) instead of WARMUP samples: what a dream sees, scored
from there on. All horizons run as one batch of step() calls. Predictions are drawn at
temperature κ (default 0: the mean of the most probable component).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import polars as pl
import torch
from tqdm import tqdm

from dreamfill.dataset import Batch, FilterReport, Sequences, filter_fills
from dreamfill.errors import LogError
from dreamfill.signals import OBSERVATIONS, UNITS, prime_length
from dreamfill.worldmodel.model import MASS_INDEX, WorldModel
from dreamfill.worldmodel.rollout import Rollout

WARMUP = 4
"""True observations fed before the model predicts on its own (§6.1)."""
HORIZONS = ("1", "10", "T", "dream")

# Targets of the world-model issue (the paper's 10.5 % is its validation MAPE, §6.1).
TARGET_MAPE_PAPER = 10.5
TARGET_MAPE_QUICK = 15.0
TARGET_H1_REL_RMSE = 0.1


@dataclass(frozen=True)
class EvalConfig:
    """How eval-wm evaluates (saved in metrics.json)."""

    kappa: float = 0.0
    """Sampling temperature of the predictions (0: mean of the most probable component)."""
    seed: int = 0
    """Seeds the sampling when kappa > 0."""
    batch_size: int = 256
    """Fillings per batch of step() calls."""


def free_from(h: str, n_samples: int) -> int:
    """First scored row of a filling of n_samples at horizon h (inputs before it are true)."""
    return prime_length(n_samples) + 1 if h == "dream" else WARMUP + 1


def primed_samples(h: str, n_samples: int) -> int:
    """True samples a free-running horizon reads before it runs on its own (0: none, it is
    teacher-forced): the dream's priming for h = dream, §6.1's warm-up (and the sample after
    it) for h = T."""
    if h == "dream":
        return prime_length(n_samples)
    return WARMUP + 1 if h == "T" else 0


def _use_true(t: int, horizons: tuple[str, ...], primed: torch.Tensor) -> torch.Tensor:
    """[H·B] whether each row's input at step t is the true observation (horizon-major);
    `primed` [H·B] holds each row's priming samples (0 for teacher-forced horizons)."""
    b = primed.shape[0] // len(horizons)
    rows = []
    for k, h in enumerate(horizons):
        if h in ("T", "dream"):
            rows.append(t < primed[k * b : (k + 1) * b])
        else:
            every = int(h)
            true = t < WARMUP or (t - WARMUP) % every == 0
            rows.append(torch.full((b,), true, dtype=torch.bool, device=primed.device))
    return torch.cat(rows)


@torch.no_grad()
def horizon_rollout(
    roll: Rollout,
    batch: Batch,
    lengths: np.ndarray,
    horizons: tuple[str, ...],
    generator: torch.Generator | None = None,
    primed_free: np.ndarray | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every horizon of a batch of fillings as one batch of the dream's model steps.

    Returns (out [H·B, L, 6], mass [H·B]) in normalised units, horizon-major: out[:, t] is
    the prediction of x_{t+1}, mass the m̂ of each filling's last step. Teacher-forced
    horizons (1, 10) start from the zero state; the free-running ones (T, dream) are primed
    by `Rollout.prime` on their first `primed_samples` true samples (or `primed_free` [B],
    ≥ 1 each, to prime on other spans), exactly as a dream is, and then fed their own
    predictions and the recorded commands.
    """
    b, length = batch.inputs.shape[:2]
    nh, hidden, dev = len(horizons), roll.hidden_size, roll.device
    n = nh * b
    inputs = batch.inputs.repeat(nh, 1, 1)  # [H·B, L, 10], horizon-major
    true_x = inputs[..., :MASS_INDEX]
    primed = torch.tensor(
        [
            int(primed_free[i]) if primed_free is not None and h in ("T", "dream")
            else primed_samples(h, int(n_s))
            for h in horizons
            for i, n_s in enumerate(lengths)
        ],
        device=dev,
    )  # fmt: skip
    # The dream's priming of the free-running rows: state, x̂ and m̂ after their true part.
    h0 = torch.zeros(n, hidden, device=dev)
    c0, x0, m0 = h0.clone(), torch.zeros(n, MASS_INDEX, device=dev), torch.zeros(n, device=dev)
    for k, h in enumerate(horizons):
        if h not in ("T", "dream"):
            continue
        rows = slice(k * b, (k + 1) * b)
        p = primed[rows].cpu().numpy()
        hh, cc, x_last, mix = roll.prime(batch.inputs[:, : int(p.max())], p)
        noise = roll.noise(1, b, generator)
        u, eps = (noise[0][0], noise[1][0]) if noise is not None else (None, None)
        x0[rows], m0[rows] = roll.first(x_last, mix, u, eps)
        h0[rows], c0[rows] = hh, cc
    buf = roll.buffer(n)
    buf[:, :hidden] = 0.0
    c = torch.zeros(n, hidden, device=dev)
    x_hat = torch.zeros(n, MASS_INDEX, device=dev)
    out = torch.zeros(n, length, MASS_INDEX, device=dev)
    mass = torch.zeros(n, device=dev)
    last = batch.last.to(dev).repeat(nh)
    for t in range(length):
        use_true = _use_true(t, horizons, primed)
        x_in = torch.where(use_true[:, None], true_x[:, t], x_hat)
        buf[:, hidden:] = inputs[:, t]
        buf[:, hidden : hidden + MASS_INDEX] = x_in
        c = roll.lstm_step(buf, c)
        noise = roll.noise(1, n, generator)
        u, eps = (noise[0][0], noise[1][0]) if noise is not None else (None, None)
        x_hat, m, _ = roll.predict(buf[:, :hidden], x_in, u, eps)
        switch = primed - 1 == t  # free rows: from here on, the dream's own primed state
        if bool(switch.any()):
            buf[switch, :hidden], c[switch] = h0[switch], c0[switch]
            x_hat[switch], m[switch] = x0[switch], m0[switch]
        out[:, t] = x_hat
        at_last = last == t
        mass[at_last] = m[at_last]
    return out, mass


@torch.no_grad()
def rollouts(
    model: WorldModel,
    seqs: Sequences,
    config: EvalConfig = EvalConfig(),
    progress: bool = True,
) -> dict:
    """Predicted observations [signal units] per horizon and the predicted final mass [kg].

    Returns {"pred": {h: list of [T, 6] arrays}, "mass": {h: [F] array}} where row t of a
    prediction array is the model's estimate of x_t (rows before `free_from` copy the truth)
    and the mass is read at each filling's last step. The rollouts are the dream's
    (`Rollout`, float32), sampled at κ = `config.kappa`.
    """
    model.eval()
    device = model.head.weight.device
    norm = seqs.normalizer
    roll = Rollout(model, norm, config.kappa)
    gen = torch.Generator(device=device).manual_seed(config.seed)
    preds: dict[str, list[np.ndarray]] = {h: [] for h in HORIZONS}
    masses: dict[str, list[np.ndarray]] = {h: [] for h in HORIZONS}
    n = len(seqs)
    starts = range(0, n, config.batch_size)
    for s in tqdm(starts, desc="eval-wm", disable=not progress, unit="batch"):
        index = np.arange(s, min(s + config.batch_size, n))
        batch = seqs.batch(index).to(device)
        b = len(index)
        out, mass = horizon_rollout(roll, batch, seqs.lengths[index], HORIZONS, gen)
        obs = norm.decode_obs(out).cpu().numpy()
        m = norm.decode_mass(mass).cpu().numpy()
        for k, h in enumerate(HORIZONS):
            for row, i in enumerate(index):
                n_samples = int(seqs.lengths[i])
                first = free_from(h, n_samples)
                truth = seqs.obs[seqs.offsets[i] : seqs.offsets[i + 1]].numpy()
                pred = np.concatenate([truth[:first], obs[k * b + row, first - 1 : n_samples - 1]])
                preds[h].append(pred)
            masses[h].append(m[k * b : (k + 1) * b])
    return {"pred": preds, "mass": {h: np.concatenate(v) for h, v in masses.items()}}


@torch.no_grad()
def free_running_errors(
    model: WorldModel, seqs: Sequences, index: np.ndarray, batch_size: int
) -> tuple[torch.Tensor, int]:
    """Squared errors of h = T rollouts (κ = 0) of fillings `index`, in normalised units.

    `rollouts`' h = T (`horizon_rollout`), but only the sums: returns (per-signal sum of
    squared errors [6] float64, number of scored steps). For the held-out free-running RMSE
    of the training log.
    """
    was_training = model.training
    device = model.head.weight.device
    roll = Rollout(model, seqs.normalizer, 0.0)
    k = len(OBSERVATIONS)
    sq, count = torch.zeros(k, dtype=torch.float64, device=device), 0
    for s in range(0, len(index), batch_size):
        part = index[s : s + batch_size]
        batch = seqs.batch(part).to(device)
        out, _ = horizon_rollout(roll, batch, seqs.lengths[part], ("T",))
        scored = batch.mask.clone()
        scored[:, :WARMUP] = False
        err = (out - batch.target_x) * scored[..., None]
        sq += (err.double() ** 2).sum((0, 1))
        count += int(scored.sum())
    model.train(was_training)
    return sq, count


def scorable(
    fills: pl.DataFrame, filter_: bool = True
) -> tuple[pl.DataFrame, FilterReport | None, int]:
    """The fillings eval-wm scores: after the paper's filter (§5.1, with `filter_`), those
    long enough to be scored after WARMUP. Returns (fillings, the filter's report or None,
    number dropped as too short)."""
    report = None
    if filter_:
        fills, report = filter_fills(fills)
    short = fills.group_by("fill_id").len().filter(pl.col("len") < WARMUP + 2)["fill_id"]
    if short.len():
        fills = fills.filter(~pl.col("fill_id").is_in(short.implode()))
    return fills, report, short.len()


def evaluate(
    model: WorldModel, normalizer, fills: pl.DataFrame, name: str
) -> tuple[Sequences, dict, dict]:
    """eval-wm without its figures: the scorable fillings of `fills` (read from `name`, the
    paper's filter applied), their rollouts at every horizon (κ = 0) and their metrics.
    Returns (sequences, rollouts, metrics)."""
    fills = scorable(fills)[0]
    if fills.height == 0:
        raise LogError(f"{name}: no filling left to score after the §5.1 filter")
    seqs = Sequences(fills, normalizer)
    with torch.inference_mode():
        result = rollouts(model, seqs, EvalConfig(), progress=False)
    return seqs, result, metrics(seqs, result)


def dream_mass_mape(model: WorldModel, normalizer, fills: pl.DataFrame, name: str) -> float:
    """Final-mass MAPE [%] at h = dream (primed on the first 10 %, then on its own under the
    recorded commands, κ = 0) over the scorable fillings of `fills` (read from `name`): how
    far from the weighed mass the dream's reward would be for fillings it never saw."""
    return evaluate(model, normalizer, fills, name)[2]["mass"]["mape_hdream"]


def members_mass_mape(members, validation) -> list[float]:
    """`dream_mass_mape` of each world model (checkpoint directories `members`) on the fills
    file `validation`: what `choose = "validated"` picks the member by."""
    from dreamfill.worldmodel.checkpoint import check_data_signals, load_checkpoint

    values = []
    for member in members:
        ckpt = load_checkpoint(member)
        fills = check_data_signals(ckpt, validation)
        values.append(dream_mass_mape(ckpt.model, ckpt.normalizer, fills, str(validation)))
    return values


def metrics(seqs: Sequences, result: dict, preset_target_mape: float | None = None) -> dict:
    """RMSE per signal and horizon (units and relative to the signal's spread), mass MAPE."""
    truth = [seqs.obs[seqs.offsets[i] : seqs.offsets[i + 1]].numpy() for i in range(len(seqs))]
    scored = np.concatenate([x[WARMUP + 1 :] for x in truth])
    spread = scored.std(0)
    out: dict = {"n_fills": len(seqs), "n_scored_steps": int(len(scored)), "horizons": {}}
    for h in HORIZONS:
        err = np.concatenate(
            [
                p[free_from(h, len(x)) :] - x[free_from(h, len(x)) :]
                for p, x in zip(result["pred"][h], truth, strict=True)
            ]
        )
        rmse = np.sqrt((err.astype(np.float64) ** 2).mean(0))
        out["horizons"][h] = {
            "rmse": dict(zip(OBSERVATIONS, rmse.tolist(), strict=True)),
            "rmse_rel": dict(zip(OBSERVATIONS, (rmse / spread).tolist(), strict=True)),
        }
    # Reference points: persistence (x̂_{t+1} = x_t) shows how much of the h = 1 error is
    # sensor noise the model cannot predict; the training-mean mass shows what MAPE is free.
    step_err = np.concatenate([x[WARMUP + 1 :] - x[WARMUP:-1] for x in truth])
    persist = np.sqrt((step_err.astype(np.float64) ** 2).mean(0))
    out["persistence_h1"] = {
        "rmse": dict(zip(OBSERVATIONS, persist.tolist(), strict=True)),
        "rmse_rel": dict(zip(OBSERVATIONS, (persist / spread).tolist(), strict=True)),
    }
    out["spread"] = dict(zip(OBSERVATIONS, spread.tolist(), strict=True))
    out["units"] = {k: UNITS[k] for k in OBSERVATIONS}
    true_m = seqs.mass.astype(np.float64)
    mass: dict = {"fill_id": seqs.fill_ids.tolist(), "true": true_m.tolist()}
    for h in HORIZONS:
        pred_m = result["mass"][h].astype(np.float64)
        rel = (pred_m - true_m) / np.abs(true_m)
        mass[f"pred_h{h}"] = pred_m.tolist()
        mass[f"mape_h{h}"] = float(np.mean(np.abs(rel)) * 100.0)
        # The signed mean: a MAPE that is mostly bias weighs every filling alike, so it keeps
        # their order; one that is not reorders them, and that is what a policy feels.
        mass[f"bias_h{h}"] = float(np.mean(rel) * 100.0)
    # The paper's Fig. 12 predicts the weight from the recorded trajectory: h = 1.
    mass["mape"] = mass["mape_h1"]
    mean_m = seqs.normalizer.mass_mean
    mass["mape_training_mean"] = float(np.mean(np.abs(mean_m - true_m) / np.abs(true_m)) * 100)
    out["mass"] = mass
    h1 = out["horizons"]["1"]["rmse_rel"]
    worst = max(h1.values())
    out["targets"] = {
        "h1_rmse_rel_max": {"value": worst, "target": TARGET_H1_REL_RMSE},
        "mass_mape": {
            "value": mass["mape"],
            "target": preset_target_mape,
            "beats_training_mean": mass["mape"] < mass["mape_training_mean"],
        },
    }
    return out


def format_metrics(m: dict) -> str:
    """A plain-text table of the metrics for the console."""
    lines = [f"{m['n_fills']} fillings, {m['n_scored_steps']} scored steps"]
    head = f"{'signal':<12}" + "".join(f"{'h=' + h:>20}" for h in HORIZONS)
    lines += ["RMSE [unit] (relative to the signal's spread):", head]
    for k in OBSERVATIONS:
        cells = "".join(
            f"{m['horizons'][h]['rmse'][k]:>10.3g} ({m['horizons'][h]['rmse_rel'][k]:.3f})"
            for h in HORIZONS
        )
        lines.append(f"{k + ' [' + UNITS[k] + ']':<12}{cells}")
    persist = "  ".join(f"{k} {m['persistence_h1']['rmse_rel'][k]:.3f}" for k in OBSERVATIONS)
    lines.append(f"for reference, persistence x(t+1) = x(t), relative RMSE: {persist}")
    mass = m["mass"]
    lines.append(
        "final mass MAPE: "
        + ", ".join(f"h={h}: {mass[f'mape_h{h}']:.2f} %" for h in HORIZONS)
        + f" (predicting the training mean: {mass['mape_training_mean']:.2f} %)"
    )
    lines.append(
        "final mass bias (mean signed error): "
        + ", ".join(f"h={h}: {mass[f'bias_h{h}']:+.2f} %" for h in HORIZONS)
    )
    t = m["targets"]
    h1 = t["h1_rmse_rel_max"]
    ok = "met" if h1["value"] < h1["target"] else "NOT met"
    lines.append(
        f"target h=1 RMSE < {h1['target']} of spread (worst signal {h1['value']:.3f}): {ok}"
    )
    mt = t["mass_mape"]
    if not mt["beats_training_mean"]:
        lines.append(
            "warning: the predicted mass is no better than the training mean's "
            f"({mass['mape_training_mean']:.2f} %); the model has not learned the weight"
        )
    if mt["target"] is not None:
        ok = "met" if mt["value"] <= mt["target"] else "NOT met"
        lines.append(f"target mass MAPE <= {mt['target']} % (got {mt['value']:.2f} %): {ok}")
    else:
        lines.append(
            f"mass MAPE {mt['value']:.2f} % (targets: paper <= {TARGET_MAPE_PAPER} %, "
            f"quick <= {TARGET_MAPE_QUICK} %)"
        )
    return "\n".join(lines)


def plot_horizons(seqs: Sequences, result: dict, position: int, path) -> None:
    """Fig. 11: the six signals of one filling, true and at each horizon."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth = seqs.obs[seqs.offsets[position] : seqs.offsets[position + 1]].numpy()
    t = seqs.t[seqs.offsets[position] : seqs.offsets[position + 1]].numpy()
    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    for j, (ax, name) in enumerate(zip(axes.flat, OBSERVATIONS, strict=True)):
        ax.plot(t, truth[:, j], color="k", lw=1.5, label="true")
        for h in HORIZONS:
            ax.plot(t, result["pred"][h][position][:, j], lw=1.0, label=f"h = {h}")
        ax.set_ylabel(f"{name} [{UNITS[name]}]")
    for ax in axes[-1]:
        ax.set_xlabel("loading time [s]")
    axes.flat[0].legend(fontsize=8)
    fig.suptitle(f"fill {int(seqs.fill_ids[position])}: world-model predictions")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_mass(m: dict, path) -> None:
    """Fig. 12: predicted vs true final mass of every filling."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    true_m = np.asarray(m["mass"]["true"])
    pred_m = np.asarray(m["mass"]["pred_h1"])
    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.scatter(true_m, pred_m, s=12)
    lo, hi = min(true_m.min(), pred_m.min()), max(true_m.max(), pred_m.max())
    ax.plot([lo, hi], [lo, hi], color="k", lw=1)
    ax.set_xlabel("true mass [kg]")
    ax.set_ylabel("predicted mass [kg]")
    ax.set_title(f"final mass, MAPE {m['mass']['mape']:.1f} %")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def finite(m: dict) -> bool:
    """Whether every metric is a finite number (NaN predictions would hide here)."""
    vals = [v for h in m["horizons"].values() for d in h.values() for v in d.values()]
    return all(math.isfinite(v) for v in [*vals, m["mass"]["mape"]])
