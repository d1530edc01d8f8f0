"""Training the world model (§4.3.1, §5.2): NLL of Eq. (10), Adam, whole-filling BPTT.

One entry point, `train`, runs the same on one process and under `torchrun` (DDP: gloo on CPU,
NCCL on GPU). Each rank takes every world-size-th filling of the global batch; the loss is
normalised by the global number of predicted values, so the averaged gradient equals the
one-process gradient of the same global batch.

A run directory holds `best/` (lowest held-out NLL: the model later stages use), `last/` (the
latest state, with optimiser state, for `--resume`) and `tensorboard/`. Batches are a pure
function of (seed, epoch), so a resumed run ends with the same weights as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import polars as pl
import torch
import torch.distributed as dist
from torch.nn.utils.rnn import pack_padded_sequence
from tqdm import tqdm

from dreamfill.dataset import (
    SPLIT_BY,
    Batch,
    Normalizer,
    ObsCoding,
    Sequences,
    epoch_batches,
    filter_fills,
    fingerprint,
    split_fills,
)
from dreamfill.errors import CheckpointError, ConfigError, UserError
from dreamfill.signals import OBSERVATIONS, prime_length
from dreamfill.worldmodel.checkpoint import (
    BEST,
    LAST,
    load_checkpoint,
    load_training_state,
    remove_stale_temporaries,
    save_checkpoint,
)
from dreamfill.worldmodel.evaluate import free_running_errors
from dreamfill.worldmodel.model import (
    MASS_INDEX,
    Mixture,
    ModelConfig,
    WorldModel,
    draw_noise,
    marginal,
    mixture_log_prob,
    sample_mixture,
)
from dreamfill.worldmodel.rollout import mixture_mean

PRECISIONS = ("float32", "bf16")


@dataclass(frozen=True)
class TrainConfig:
    """How the world model is trained (saved with every checkpoint)."""

    batch_size: int = 64
    """Fillings per global batch (split over DDP ranks)."""
    lr: float = 1e-3
    """Adam learning rate."""
    grad_clip: float = 1.0
    """Clip the global gradient norm to this (exploding gradients in long BPTT)."""
    max_epochs: int = 100
    """Upper bound on passes over the training split."""
    patience: int = 10
    """Early stopping: stop after this many epochs without a better held-out NLL."""
    test_fraction: float = 0.05
    """Held-out share of the fillings (the paper: 5 %, §5.2)."""
    split_by: str = "fill"
    """Split unit: 'fill', 'pile' or 'site'."""
    seed: int = 0
    """Seeds weight initialisation, the split and the batch order."""
    mass_weight: float = 1.0
    """Weight of the final-mass NLL term in the optimised loss (Eq. 10: 1)."""
    precision: str = "float32"
    """'float32', or 'bf16' autocast (CPUs with AVX512-BF16/AMX, or GPUs with bf16)."""
    filter: bool = True
    """Apply the paper's filter (§5.1: < 15 s, > 6 000 kg) before splitting."""
    checkpoint_every: int = 0
    """Also save `last/` every this many batches (0: only at the end of each epoch)."""
    split_seed: int = -1
    """Seeds the train/held-out split instead of `seed` (−1: `seed`). Ensemble members share
    it, so they share the split and the normaliser."""
    bootstrap: bool = False
    """Train on a bootstrap resample of the training fillings (drawn with replacement, seeded
    by `seed`): the bootstrapped ensembles of PETS/MBPO."""
    multi_step: int = 0
    """Free-running steps K of the multi-step loss (0: off, the paper's teacher forcing). From
    one random point of every filling after its priming share, the model runs K steps on its
    own mixture means (differentiable: no sampling, unlike the scheduled sampling that was
    tried and removed) with the recorded commands, and the NLL of the true x over those steps
    is added to the loss. The state at the start point comes from teacher forcing (detached)."""
    multi_step_weight: float = 1.0
    """Weight of the multi-step NLL (per predicted value) against the teacher-forced one."""
    multi_step_kappa: float = 0.0
    """What the multi-step loss's free runs feed back: 0, the mixture mean; > 0, a draw of the
    mixture at this temperature, as a dream draws (`sample_mixture`: the component chosen
    without gradient, its Gaussian reparameterised, so the gradient flows through μ and σ),
    so the model learns to run on its own noisy samples. Unlike a dream's, these x̂ are not
    held to the sensors' range: a clamp would cut the gradient where it holds."""
    dream_mass: float = 0.0
    """Weight of the dream's mass loss (0: off, Eq. 10 only): every training filling is also
    run as the dream runs it — primed on its first 10 %, then free on the model's own mixture
    means with the recorded commands (once an epoch, no gradient) — and the NLL of its weighed
    mass from the state where that free run reaches the filling's last sample is added
    (× mass_weight, gradient into the MDN head only). Eq. 10 teaches the mass head only on
    teacher-forced states, but a dream reads m̂ from its own free-running state at the exit;
    there the teacher-forced head guesses."""
    dream_mass_kappa: float = 0.0
    """What the dream's mass loss's free runs feed back: 0, the mixture means; > 0, draws at
    this temperature (seeded by seed and epoch), held to the sensors' range, as a dream's
    (the steps of `dream_mass_steps` still feed the means)."""
    dream_mass_steps: int = 0
    """Steps at the end of the dream's mass loss's free runs that carry the gradient into the
    LSTM (0: the MDN head only), so that the model learns to keep what entered the bucket in
    its own free-running state."""
    input_noise: float = 0.0
    """Std (normalised units) of Gaussian noise added to the observation inputs x_t while
    training, never to the targets: against exposure bias, the model cannot copy x_t and must
    track the state from its history and the commands, as it must when it runs free in a
    dream. Drawn from a generator seeded by (seed, step, rank), so resuming stays exact; under
    DDP each rank draws its own noise. 0: the paper's teacher forcing."""

    def __post_init__(self) -> None:
        checks = {
            "batch_size": self.batch_size >= 1,
            "lr": self.lr > 0,
            "grad_clip": self.grad_clip > 0,
            "max_epochs": self.max_epochs >= 1,
            "patience": self.patience >= 1,
            "test_fraction": 0 < self.test_fraction < 1,
            "split_by": self.split_by in SPLIT_BY,
            "mass_weight": self.mass_weight >= 0,
            "precision": self.precision in PRECISIONS,
            "checkpoint_every": self.checkpoint_every >= 0,
            "input_noise": self.input_noise >= 0,
            "multi_step": self.multi_step >= 0,
            "multi_step_weight": self.multi_step_weight >= 0,
            "multi_step_kappa": self.multi_step_kappa >= 0,
            "dream_mass": self.dream_mass >= 0,
            "dream_mass_steps": self.dream_mass_steps >= 0,
            "dream_mass_kappa": self.dream_mass_kappa >= 0,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ConfigError(
                f"train config field {bad[0]!r} = {getattr(self, bad[0])!r} is invalid "
                f"(batch_size/max_epochs/patience >= 1, lr/grad_clip > 0, test_fraction in "
                f"(0, 1), split_by in {SPLIT_BY}, precision in {PRECISIONS}, input_noise >= 0)"
            )

    @property
    def split_seed_used(self) -> int:
        """The seed of the train/held-out split: `split_seed`, or `seed` when it is −1."""
        return self.seed if self.split_seed < 0 else self.split_seed


class TrainingDiverged(UserError):
    """The loss became NaN or inf; the last good checkpoint is kept."""


# --- the loss (Eq. 10) -----------------------------------------------------------------------


def sequence_nll(
    mixture: Mixture, batch: Batch, coding: ObsCoding | None = None
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Summed NLL of x_{t+1} over real steps and of m at each filling's last step.

    Returns (nll_x_sum, nll_m_sum, values): the NLL of the observations (marginal over x), of
    the final mass (marginal over m) and the number of predicted values they cover
    (6 per step + 1 per filling). Computed in float32 whatever the autocast precision.
    `coding` (a residual model's `ObsCoding`) maps x_{t+1} to the model's target; the NLL is
    still of the normalised x_{t+1} (the change of variables adds a constant), so residual and
    absolute models report comparable numbers.
    """
    mix = Mixture(*(v.float() for v in mixture))
    coding = coding or ObsCoding(None)
    target_x = coding.target(batch.inputs[..., :MASS_INDEX], batch.target_x)
    lp_x = mixture_log_prob(*marginal(mix, slice(0, MASS_INDEX)), target_x) - coding.log_det()
    nll_x = -(lp_x * batch.mask).sum()
    rows = torch.arange(batch.last.shape[0], device=batch.last.device)
    last = Mixture(*(v[rows, batch.last] for v in marginal(mix, MASS_INDEX)))
    nll_m = -mixture_log_prob(*last, batch.target_m.unsqueeze(-1)).sum()
    values = len(OBSERVATIONS) * int(batch.mask.sum()) + int(batch.last.shape[0])
    return nll_x, nll_m, values


def multi_step_nll(
    model: WorldModel, batch: Batch, coding: ObsCoding, steps: int, seed: int,
    kappa: float = 0.0,
) -> tuple[torch.Tensor, int]:  # fmt: skip
    """Summed NLL of x over `steps` free-running steps from one random start per filling.

    The start t0 of each filling is drawn (seeded) in [prime_length, last − steps]; the state
    after reading the true inputs up to t0 comes from the LSTM (detached), then the model's
    own mixture mean (κ = 0) or a reparameterised draw at temperature κ (the noise seeded) is
    fed back with the recorded commands and time. Returns (NLL sum,
    number of predicted x values); fillings shorter than the priming plus `steps` are left out.
    """
    n_steps = batch.mask.sum(1).cpu().numpy()  # model steps per filling (T − 1)
    lo = np.array([prime_length(int(n) + 1) for n in n_steps])
    hi = n_steps - steps
    ok = np.flatnonzero(hi >= lo)
    if ok.size == 0:
        return batch.inputs.new_zeros(()), 0
    rng = np.random.default_rng(seed)
    t0 = rng.integers(lo[ok], hi[ok] + 1)
    rows = torch.from_numpy(ok).to(batch.inputs.device)
    inputs = batch.inputs[rows]
    with torch.no_grad():
        packed = pack_padded_sequence(
            inputs, torch.from_numpy(t0), batch_first=True, enforce_sorted=False
        )
        _, state = model.lstm(packed)
    t0_t = torch.from_numpy(t0).to(inputs.device)
    idx = torch.arange(len(ok), device=inputs.device)
    x = inputs[idx, t0_t, :MASS_INDEX]  # the true x at the start
    nll = inputs.new_zeros(())
    if kappa > 0:
        gen = torch.Generator(device=inputs.device).manual_seed(seed)
        u, eps = draw_noise((steps, len(ok)), MASS_INDEX, gen, inputs.device)
    for j in range(steps):
        step_in = torch.cat([x, inputs[idx, t0_t + j, MASS_INDEX:]], 1)
        mix, state = model.step(step_in, state)
        mix_x = marginal(Mixture(*(v.float() for v in mix)), slice(0, MASS_INDEX))
        target = coding.target(x, batch.target_x[rows][idx, t0_t + j])
        nll = nll - (mixture_log_prob(*mix_x, target) - coding.log_det()).sum()
        fed = mixture_mean(mix_x) if kappa == 0 else sample_mixture(mix_x, kappa, u[j], eps[j])
        x = coding.next_obs(x, fed)
    return nll, len(ok) * steps * MASS_INDEX


class DreamStates(NamedTuple):
    """Where each training filling's free run (the dream's) stands `back` steps before its
    last sample: the LSTM state and the model's x̂ there (the input of the next step)."""

    h: torch.Tensor
    """[F, H]"""
    c: torch.Tensor
    """[F, H]"""
    x: torch.Tensor
    """[F, 6] normalised x̂ fed at the next step."""


@torch.no_grad()
def dream_final_states(
    model: WorldModel, seqs: Sequences, coding: ObsCoding, device: torch.device,
    chunk: int = 512, back: int = 0, kappa: float = 0.0, seed: int = 0,
    bounds: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> DreamStates:  # fmt: skip
    """Each filling's free run (the dream's: primed on its first 10 %, then on the model's own
    mixture means, or with κ > 0 its draws from a generator seeded by `seed`, with the
    recorded commands), stopped `back` steps before the state where it reaches its last
    sample (back = 0: that state, the one a dream reads m̂ from at the exit; `x` is then
    unused). `bounds`: normalised (low, high) the fed x̂ is held to, as a dream holds it."""
    gen = torch.Generator(device=device).manual_seed(seed) if kappa > 0 else None
    hs, cs, xs = [], [], []
    for start in range(0, len(seqs), chunk):
        batch = seqs.batch(np.arange(start, min(start + chunk, len(seqs)))).to(device)
        inputs, last = batch.inputs, batch.last
        prime = torch.tensor([prime_length(int(n) + 1) for n in batch.mask.sum(1).tolist()])
        p0 = int(prime.min())
        packed = pack_padded_sequence(inputs, torch.full_like(prime, p0), batch_first=True,
                                      enforce_sorted=False)  # fmt: skip
        _, (h, c) = model.lstm(packed)
        h, c = h[0], c[0]
        x = inputs[:, p0 - 1, :MASS_INDEX]
        stop = (last - back).clamp(min=p0 - 1)
        keep_h, keep_c, keep_x = h.clone(), c.clone(), x.clone()
        prime = prime.to(device)
        end = inputs.shape[1] - 1
        for t in range(p0, int(stop.max()) + 2):
            mix_x = marginal(model.mixture(h), slice(0, MASS_INDEX))
            if gen is None:
                fed = mixture_mean(mix_x)
            else:
                u, eps = draw_noise((len(x),), MASS_INDEX, gen, device)
                fed = sample_mixture(mix_x, kappa, u, eps)
            free = coding.next_obs(x, fed)
            if bounds is not None:
                free = free.clamp(*bounds)
            x = torch.where((t < prime)[:, None], inputs[:, min(t, end), :MASS_INDEX],
                            free)  # fmt: skip
            here = (t == stop + 1)[:, None]  # the state after reading stop, x̂ at stop + 1
            keep_x = torch.where(here, x, keep_x)
            if t > int(stop.max()):
                break
            h, c = model.cell(torch.cat([x, inputs[:, t, MASS_INDEX:]], 1), h, c)
            done = (t == stop)[:, None]
            keep_h, keep_c = torch.where(done, h, keep_h), torch.where(done, c, keep_c)
        hs.append(keep_h)
        cs.append(keep_c)
        xs.append(keep_x)
    return DreamStates(torch.cat(hs), torch.cat(cs), torch.cat(xs))


def dream_mass_nll(
    model: WorldModel, start: DreamStates, batch: Batch, coding: ObsCoding, back: int
) -> torch.Tensor:
    """Summed NLL of the batch's final masses where their free runs reach the last sample,
    from `start` (their states `back` steps before): the last `back` steps of the free run
    carry the gradient into the LSTM, the head reads the end (back = 0: the head only)."""
    h, c, x = start
    if back:
        last = batch.last
        rows = torch.arange(len(last), device=last.device)
        first = (last - back + 1).clamp(min=0)
        final = h
        for j in range(back):
            t = first + j
            live = (t <= last)[:, None]
            if j:
                mean = mixture_mean(marginal(model.mixture(h), slice(0, MASS_INDEX)))
                x = coding.next_obs(x, mean)
            h, c = model.cell(torch.cat([x, batch.inputs[rows, t.clamp(max=last), MASS_INDEX:]],
                                        1), h, c)  # fmt: skip
            final = torch.where(live, h, final)
        h = final
    mix = Mixture(*(v.float() for v in marginal(model.mixture(h), MASS_INDEX)))
    return -mixture_log_prob(*mix, batch.target_m.unsqueeze(-1)).sum()


def corrupt_observations(inputs: torch.Tensor, std: float, seed: int) -> torch.Tensor:
    """A copy of model inputs [..., 10] with N(0, std²) noise on the observation channels."""
    gen = torch.Generator(device=inputs.device).manual_seed(seed)
    noise = torch.randn(
        (*inputs.shape[:-1], MASS_INDEX), generator=gen, device=inputs.device, dtype=inputs.dtype
    )
    out = inputs.clone()
    out[..., :MASS_INDEX] += std * noise
    return out


# --- devices, precision, processes -----------------------------------------------------------


def resolve_device(device: str) -> torch.device:
    """'cpu', 'cuda' or 'cuda:N'; a clear error when CUDA is asked for and absent."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):  # 'tpu', 'gpu0': not a torch device string at all
        raise ConfigError(f"device {device!r}: expected 'cpu' or 'cuda[:N]'") from None
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"device {device!r}: expected 'cpu' or 'cuda[:N]'")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r} asked for, but no CUDA device is available")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ConfigError(
            f"device {device!r}: this machine has {torch.cuda.device_count()} CUDA device(s)"
        )
    return dev


def cpu_has_native_bf16() -> bool:
    """AMX or AVX512-BF16 (oneDNN would emulate bf16 elsewhere, slower than float32)."""
    cpu = torch.cpu
    checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    found = [getattr(cpu, name) for name in checks if hasattr(cpu, name)]
    if not found:  # older torch: fall back to oneDNN's own test
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return any(f() for f in found)


def check_precision(precision: str, device: torch.device) -> None:
    """bf16 only where the hardware computes it natively."""
    if precision not in PRECISIONS:
        raise ConfigError(f"precision {precision!r}; expected one of {PRECISIONS}")
    if precision == "float32":
        return
    if device.type == "cuda" and not torch.cuda.is_bf16_supported():
        raise ConfigError(f"precision 'bf16' asked for, but {device} does not support bf16")
    if device.type == "cpu" and not cpu_has_native_bf16():
        raise ConfigError(
            "precision 'bf16' asked for, but this CPU lacks native bf16 (AVX512-BF16 or AMX); "
            "use --precision float32"
        )


def autocast(precision: str, device: torch.device) -> torch.autocast:
    """The autocast context for a precision (disabled for float32)."""
    return torch.autocast(
        device.type, dtype=torch.bfloat16, enabled=precision == "bf16", cache_enabled=False
    )


@dataclass(frozen=True)
class Dist:
    """This process's place in a (possibly one-process) DDP group."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> Dist:
    """Join the torchrun group when WORLD_SIZE > 1 (gloo on CPU, NCCL on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return Dist()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def _all_sum(values: list[float], d: Dist, device: torch.device) -> list[float]:
    if d.world == 1:
        return values
    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return t.tolist()


# --- evaluation of the held-out NLL ----------------------------------------------------------


@torch.no_grad()
def evaluate_nll(
    model: WorldModel,
    seqs: Sequences,
    batch_size: int,
    device: torch.device,
    precision: str = "float32",
    d: Dist = Dist(),
) -> dict[str, float]:
    """Held-out NLL in nats per predicted value (and per x value, per filling's mass)."""
    model.eval()
    coding = seqs.normalizer.obs_coding(model.config.residual, device)
    sums = [0.0, 0.0, 0.0, 0.0]  # nll_x, nll_m, x values, fillings
    mine = np.arange(len(seqs))[d.rank :: d.world]
    for i in range(0, len(mine), batch_size):
        batch = seqs.batch(mine[i : i + batch_size]).to(device)
        with autocast(precision, device):
            mixture, _ = model(batch.inputs)
        nll_x, nll_m, values = sequence_nll(mixture, batch, coding)
        n = batch.last.shape[0]
        step = [nll_x.item(), nll_m.item(), values - n, n]
        sums = [a + b for a, b in zip(sums, step, strict=True)]
    nll_x, nll_m, n_x, n_m = _all_sum(sums, d, device)
    model.train()
    return {
        "nll": (nll_x + nll_m) / (n_x + n_m),
        "nll_x": nll_x / n_x,
        "nll_m": nll_m / n_m,
    }


FREE_RUN_BATCH = 256
"""Held-out fillings per batch of the epoch's free runs: they step in Python, one model step at
a time, so fewer and wider batches are what costs less (81 held-out fillings of the quick
pipeline, 64 units, 1 thread: 0.41 s in one batch against 1.5 s in batches of 16, a sixth of
an epoch; the RMSE agrees to about 1e-7 relative, the training is untouched)."""


@torch.no_grad()
def free_running_rmse(
    model: WorldModel, seqs: Sequences, batch_size: int, device: torch.device, d: Dist = Dist()
) -> float:
    """Held-out RMSE of h = T rollouts (κ = 0), normalised units, averaged over the signals.

    What the dream sees: the model fed its own predictions. Teacher-forced NLL can improve
    while this diverges, so the epoch log shows both (early stopping still uses the NLL).
    """
    mine = np.arange(len(seqs))[d.rank :: d.world]
    sq, count = free_running_errors(model, seqs, mine, batch_size)
    sums = _all_sum([*sq.tolist(), float(count)], d, device)
    n = max(sums[-1], 1.0)
    return float(np.mean([math.sqrt(v / n) for v in sums[:-1]]))


# --- training --------------------------------------------------------------------------------


@dataclass
class TrainResult:
    """What a call to `train` did."""

    out: Path
    """The run directory."""
    epochs: int
    """Epochs completed in total (this call and any it resumed)."""
    best_nll: float
    """Lowest held-out NLL [nats per predicted value]."""
    finished: bool
    """False when stopped by `max_batches` (resume to continue)."""
    stopped_early: bool
    """True when early stopping ended the run."""
    samples_per_s: float
    """Mean training throughput of this call (model steps of all ranks per second)."""


def _config_diff(a: dict, b: dict) -> list[str]:
    return [
        f"{k}: {a.get(k)!r} != {b.get(k)!r}"
        for k in sorted(set(a) | set(b))
        if a.get(k) != b.get(k)
    ]


def combine_fills(tables: list[pl.DataFrame]) -> pl.DataFrame:
    """Several fills tables as one (e.g. the worksite's and an exploring operators' set): each
    table's fill ids shifted past the previous tables', rows in order."""
    if not tables:
        raise ConfigError("no fills table to combine")
    out, offset = [], 0
    for table in tables:
        ids = table["fill_id"]
        out.append(table.with_columns(pl.col("fill_id") - int(ids.min()) + offset))
        offset += int(ids.max()) - int(ids.min()) + 1
    return pl.concat(out, how="vertical_relaxed") if len(out) > 1 else out[0]


def prepare_data(
    fills: pl.DataFrame, config: TrainConfig
) -> tuple[pl.DataFrame, pl.DataFrame, Normalizer, dict]:
    """Filter, split and fit the normaliser on the training split only; provenance for meta."""
    report = None
    if config.filter:
        fills, report = filter_fills(fills)
    train_df, test_df = split_fills(
        fills, config.test_fraction, config.split_seed_used, config.split_by
    )
    normalizer = Normalizer.fit(train_df)
    info = {
        "data": fingerprint(fills),
        "filter": dataclasses.asdict(report) if report else None,
        "split": {
            "by": config.split_by,
            "train_fill_ids": sorted(train_df["fill_id"].unique().to_list()),
            "test_fill_ids": sorted(test_df["fill_id"].unique().to_list()),
        },
    }
    return train_df, test_df, normalizer, info


def train(
    fills: pl.DataFrame,
    model_config: ModelConfig,
    config: TrainConfig,
    out: str | Path,
    *,
    resume: bool = False,
    device: str = "cpu",
    max_batches: int | None = None,
    source: str = "<fills>",
    progress: bool = True,
    log=print,
    extra: dict | None = None,
) -> TrainResult:
    """Train a world model on a fills table into the run directory `out`.

    `max_batches` stops after that many batches of this call, saving `last/` (for jobs with a
    time limit; `resume=True` continues exactly where it stopped). `extra` goes into every
    checkpoint's meta.json.
    """
    out = Path(out)
    dev = resolve_device(device)
    check_precision(config.precision, dev)
    d = init_distributed(dev)
    if d.world > 1 and dev.type == "cuda":
        dev = torch.device("cuda", d.local_rank)
        torch.cuda.set_device(dev)

    train_df, test_df, normalizer, info = prepare_data(fills, config)
    info["data"]["source"] = str(source)
    info.update(extra or {})
    if d.main and info["filter"]:
        log(
            f"filter (§5.1): kept {info['filter']['n_kept']} of {info['filter']['n_fills']} "
            f"fillings (duration >= 15 s: {info['filter']['too_long']}, mass <= 6000 kg: "
            f"{info['filter']['too_light']}, too short: {info['filter']['too_short']})"
        )
    train_seqs = Sequences(train_df, normalizer, keep_raw=False)
    test_seqs = Sequences(test_df, normalizer, keep_raw=False)
    if d.main:
        log(
            f"split by {config.split_by} (seed {config.split_seed_used}): "
            f"{len(train_seqs)} training, "
            f"{len(test_seqs)} held-out fillings; {train_seqs.n_steps} training steps"
        )
    if d.world > 1 and config.batch_size < d.world:
        raise ConfigError(f"batch_size {config.batch_size} is smaller than {d.world} ranks")

    coding = normalizer.obs_coding(model_config.residual, dev)
    torch.manual_seed(config.seed)
    model = WorldModel(model_config).to(dev)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    loop = {"epoch": 0, "batch": 0, "step": 0, "best_nll": math.inf, "bad_epochs": 0}
    resumed_dream_final = dream_final = None
    history: list[dict] = []

    last_dir, best_dir = out / LAST, out / BEST
    if resume:
        ckpt = load_checkpoint(last_dir, map_location=dev)
        if ckpt.meta.get("data", {}).get("sha256") != info["data"]["sha256"]:
            raise CheckpointError(
                f"{last_dir}: trained on other data (sha256 {ckpt.meta.get('data')}) than "
                f"{source} (sha256 {info['data']['sha256']}); resume only with the same data"
            )
        # A resumed run may stop later or earlier; everything else must match to be exact.
        stops = {"max_epochs", "patience"}
        # Fields newer than the checkpoint were at their defaults when it was trained.
        saved = {**dataclasses.asdict(TrainConfig()), **ckpt.train_config}
        saved_cfg = {k: v for k, v in saved.items() if k not in stops}
        diff = _config_diff(
            saved_cfg, {k: v for k, v in dataclasses.asdict(config).items() if k not in stops}
        )
        diff += _config_diff(dataclasses.asdict(ckpt.config), dataclasses.asdict(model_config))
        if diff:
            raise CheckpointError(f"{last_dir}: resumed with another config ({'; '.join(diff)})")
        state = load_training_state(last_dir, map_location=str(dev))
        model.load_state_dict(ckpt.model.state_dict())
        try:
            optimizer.load_state_dict(state["optimizer"])
            resumed_dream_final = state["dream_final"] if "dream_final" in state else None
            loop = {k: state["loop"][k] for k in loop}
            if not all(
                isinstance(v, int | float) and not isinstance(v, bool) for v in loop.values()
            ):
                raise TypeError(f"loop state {loop} holds non-numbers")
        except (KeyError, TypeError, ValueError, IndexError) as err:
            raise CheckpointError(
                f"{last_dir}: malformed training state ({err!r}); expected the optimizer and loop "
                "state train-wm saves (start a new run with another --out)"
            ) from err
        history = list(ckpt.meta.get("history", []))
        if d.main:
            log(f"resumed from {last_dir} at epoch {loop['epoch']}, batch {loop['batch']}")
    elif last_dir.exists() or best_dir.exists():
        raise CheckpointError(
            f"{out}: already holds a training run; pass --resume to continue it or choose "
            "another --out"
        )

    if d.main:
        for directory in (last_dir, best_dir):
            remove_stale_temporaries(directory)
    ddp_model = model
    if d.world > 1:
        ddp_model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[dev.index] if dev.type == "cuda" else None
        )

    stopped_early = loop["bad_epochs"] >= config.patience
    finished = stopped_early or loop["epoch"] >= config.max_epochs
    writer = None
    if d.main and not finished:  # a finished run resumed writes nothing (no new event file)
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tensorboard"), purge_step=loop["step"])

    def save(directory: Path, with_state: bool) -> None:
        if not d.main:
            return
        json_loop = {
            **loop,
            "best_nll": loop["best_nll"] if math.isfinite(loop["best_nll"]) else None,
        }
        extra = {**info, "loop": json_loop, "history": history}
        state = {"optimizer": optimizer.state_dict(), "loop": dict(loop)} if with_state else None
        if state is not None and dream_final is not None:  # this epoch's free runs, for resume
            state["dream_final"] = list(dream_final)
        save_checkpoint(
            directory, model, normalizer, config, extra, training_state=state, overwrite=True
        )

    pool = np.arange(len(train_seqs))  # the fillings batches draw from
    if config.bootstrap:
        pool = np.sort(
            np.random.default_rng([config.seed, 0xB007]).integers(0, len(pool), len(pool))
        )
    # SIGTERM (a job scheduler's stop) is handled like SIGINT: finish the batch, save last/
    # with the training state, return unfinished (resume with --resume).
    stop_signal: list[int] = []
    handlers = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        try:
            handlers[signum] = signal.signal(signum, lambda n, _f: stop_signal.append(n))
        except ValueError:  # not the main thread: signals stay with the caller
            pass
    done_batches, samples, t_start = 0, 0, time.perf_counter()
    model.train()
    while not finished:
        epoch = loop["epoch"]
        batches = [pool[b] for b in epoch_batches(len(pool), config.batch_size, config.seed, epoch)]
        if config.dream_mass:  # once an epoch: the batches' free runs are at most an epoch old
            if loop["batch"] and resumed_dream_final is not None:  # resumed inside the epoch
                dream_final = DreamStates(*(v.to(dev) for v in resumed_dream_final))
            else:
                back = config.dream_mass_steps
                dream_final = dream_final_states(
                    model, train_seqs, coding, dev, back=back, kappa=config.dream_mass_kappa,
                    seed=config.seed * 1_000_003 + epoch,
                    bounds=normalizer.obs_bounds(dev) if config.dream_mass_kappa > 0 else None,
                )
            resumed_dream_final = None
        if d.world > 1:  # every rank needs at least one filling of each batch
            batches = [b for b in batches if len(b) >= d.world]
        bar = tqdm(
            total=len(batches),
            initial=loop["batch"],
            desc=f"epoch {epoch + 1}/{config.max_epochs}",
            disable=not (progress and d.main),
            unit="batch",
            dynamic_ncols=True,
        )
        while loop["batch"] < len(batches):
            index = batches[loop["batch"]]
            t0 = time.perf_counter()
            batch = train_seqs.batch(index[d.rank :: d.world]).to(dev)
            inputs = batch.inputs
            if config.input_noise > 0:
                seed = (config.seed * 1_000_003 + loop["step"]) * 1_009 + d.rank
                inputs = corrupt_observations(inputs, config.input_noise, seed)
            with autocast(config.precision, dev):
                mixture, _ = ddp_model(inputs)
            nll_x, nll_m, values = sequence_nll(mixture, batch, coding)
            if config.multi_step:
                seed = (config.seed * 1_000_003 + loop["step"]) * 1_013 + d.rank
                ms_nll, ms_values = multi_step_nll(
                    model, batch, coding, config.multi_step, seed, config.multi_step_kappa
                )
            if config.dream_mass:
                rows = torch.as_tensor(index[d.rank :: d.world], device=dev)
                start = DreamStates(*(v[rows] for v in dream_final))
                dm_nll = dream_mass_nll(model, start, batch, coding, config.dream_mass_steps)
            g_nll_x, g_nll_m, g_values, g_steps, g_stop = _all_sum(
                [nll_x.item(), nll_m.item(), values, float(batch.mask.sum()), len(stop_signal)],
                d,
                dev,
            )
            if not math.isfinite(g_nll_x + g_nll_m):
                ids = train_seqs.fill_ids[index].tolist()
                bar.close()
                _restore(handlers)
                raise TrainingDiverged(
                    f"loss became {g_nll_x + g_nll_m} at epoch {epoch + 1}, batch "
                    f"{loop['batch'] + 1} (fill ids {ids}); the last good checkpoint in "
                    f"{out} is kept. Check those fillings or lower the learning rate."
                )
            # Normalised by the global count; DDP averages over ranks, hence × world.
            loss = (nll_x + config.mass_weight * nll_m) * (d.world / g_values)
            if config.multi_step and ms_values:
                # per predicted value of this rank's free runs (DDP averages the ranks)
                loss = loss + config.multi_step_weight * ms_nll / ms_values
            if config.dream_mass:
                w = config.dream_mass * config.mass_weight
                loss = loss + w * dm_nll * (d.world / g_values)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            optimizer.step()
            dt = time.perf_counter() - t0
            loop["batch"] += 1
            loop["step"] += 1
            done_batches += 1
            samples += int(g_steps)
            nll = (g_nll_x + g_nll_m) / g_values
            bar.set_postfix(nll=f"{nll:.3f}", samples_s=f"{g_steps / dt:,.0f}")
            bar.update()
            if writer is not None:
                writer.add_scalar("train/nll", nll, loop["step"])
                writer.add_scalar("train/samples_per_s", g_steps / dt, loop["step"])
                writer.add_scalar("train/grad_norm", float(grad_norm), loop["step"])
            every = config.checkpoint_every
            if every and loop["step"] % every == 0 and loop["batch"] < len(batches):
                save(last_dir, True)
            if g_stop or (max_batches is not None and done_batches >= max_batches):
                bar.close()
                save(last_dir, True)
                _close(writer, d)
                _restore(handlers)
                if g_stop and d.main:
                    log(f"stopped by a signal; saved {last_dir} (continue with --resume)")
                return TrainResult(
                    out, loop["epoch"], loop["best_nll"], False, False, _rate(samples, t_start)
                )
        bar.close()
        held_out = evaluate_nll(model, test_seqs, config.batch_size, dev, config.precision, d)
        held_out["free_rmse"] = free_running_rmse(model, test_seqs, FREE_RUN_BATCH, dev, d)
        loop["epoch"] += 1
        loop["batch"] = 0
        history.append({"epoch": loop["epoch"], "step": loop["step"], **held_out})
        if writer is not None:
            for k, v in held_out.items():
                writer.add_scalar(f"test/{k}", v, loop["step"])
        improved = held_out["nll"] < loop["best_nll"]
        if improved:
            loop["best_nll"], loop["bad_epochs"] = held_out["nll"], 0
        else:
            loop["bad_epochs"] += 1
        if d.main:
            log(
                f"epoch {loop['epoch']}: held-out NLL {held_out['nll']:.4f} nats/value "
                f"(x {held_out['nll_x']:.4f}, mass {held_out['nll_m']:.4f}); free-running "
                f"(h = T) RMSE {held_out['free_rmse']:.3f} of the signals' std"
                + (" best" if improved else "")
            )
        if improved:
            save(best_dir, False)
        stopped_early = loop["bad_epochs"] >= config.patience
        finished = stopped_early or loop["epoch"] >= config.max_epochs
        save(last_dir, True)
        if d.world > 1:
            dist.barrier()
    _close(writer, d)
    _restore(handlers)
    return TrainResult(
        out, loop["epoch"], loop["best_nll"], True, stopped_early, _rate(samples, t_start)
    )


def train_ensemble(
    fills: pl.DataFrame,
    model_config: ModelConfig,
    config: TrainConfig,
    out: str | Path,
    members: int,
    *,
    resume: bool = False,
    log=print,
    extra: dict | None = None,
    jobs: int = 1,
    grow: bool = False,
    **kwargs,
) -> list[TrainResult]:
    """Train `members` world models into one ensemble directory `out`.

    Member k is an ordinary training run in `out/member-k` (its own best/, last/, resume and
    checkpoint errors) with seed `config.seed + k`; all share the split (and so the
    normaliser) of `config.seed`. With `config.bootstrap` each trains on its own bootstrap
    resample. `out/ensemble.json` lists the members; `resume` continues every member where it
    stopped (finished ones return at once); with `grow` it may also add members to a smaller
    ensemble (the new ones with the next seeds, the split unchanged). Members are trained one
    after another, or `jobs`
    at a time in processes that share this process's torch threads (each member's numbers
    are those of a lone run with that many threads): PyTorch's fused LSTM per member is
    faster on CPU than one batched module stepped in Python (see the ensemble benchmark in
    the README), and a 64-unit LSTM does not keep two cores busy.
    """
    import json

    from dreamfill.savedmodel import write_json_atomic
    from dreamfill.worldmodel.checkpoint import ENSEMBLE, ensemble_members

    if members < 1:
        raise ConfigError(f"--ensemble must be >= 1 members, got {members}")
    out = Path(out)
    names = [f"member-{k}" for k in range(members)]
    index = out / ENSEMBLE
    if index.exists():
        existing = [p.name for p in ensemble_members(out)]
        if not resume:
            raise CheckpointError(
                f"{out}: already holds an ensemble; pass --resume to continue it or choose "
                "another --out"
            )
        if existing != names and not (grow and existing == names[: len(existing)]):
            raise CheckpointError(
                f"{index}: lists members {existing}, but {members} were asked for; resume "
                "with the same --ensemble"
            )
        if existing != names:  # grown: list every member, the old ones' seeds and split kept
            doc = json.loads(index.read_text())
            write_json_atomic(index, doc | {"members": names,
                                            "seeds": [config.seed + k for k in range(members)]})
    elif resume:
        raise CheckpointError(f"{index}: missing, nothing to resume")
    else:
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(index, {
            "members": names,
            "seeds": [config.seed + k for k in range(members)],
            "split_seed": config.split_seed_used,
            "bootstrap": config.bootstrap,
        })  # fmt: skip
    split_seed = config.split_seed_used
    runs = []
    for k, name in enumerate(names):
        member_cfg = dataclasses.replace(config, seed=config.seed + k, split_seed=split_seed)
        again = resume and (out / name / LAST).exists()
        member_kwargs = {"resume": again, "extra": {**(extra or {}), "ensemble_member": k},
                         **kwargs}  # fmt: skip
        runs.append((member_cfg, out / name, member_kwargs))
    jobs = max(1, min(jobs, members))
    if jobs == 1:
        results = []
        for k, (member_cfg, member_dir, member_kwargs) in enumerate(runs):
            log(f"ensemble member {k + 1}/{members} (seed {member_cfg.seed}) → {member_dir}")
            result = train(fills, model_config, member_cfg, member_dir, log=log,
                           **member_kwargs)  # fmt: skip
            results.append(result)
            if not result.finished:  # stopped by max_batches: resume continues here
                break
        return results
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    threads = max(1, torch.get_num_threads() // jobs)
    log(f"ensemble: {members} members, {jobs} at a time, {threads} torch thread(s) each")
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(jobs, mp_context=ctx) as pool:
        futures = [
            pool.submit(_train_member, threads, fills, model_config, member_cfg, member_dir,
                        {**member_kwargs, "progress": False})  # fmt: skip
            for member_cfg, member_dir, member_kwargs in runs
        ]
        return [f.result() for f in futures]


def _train_member(threads: int, fills, model_config, config, out: Path, kwargs: dict):
    """One ensemble member in a worker process (`train_ensemble(jobs > 1)`), its lines
    prefixed with its directory's name."""
    torch.set_num_threads(threads)
    prefix = f"{out.name}: "
    return train(fills, model_config, config, out, log=lambda line: print(prefix + line,
                                                                          flush=True), **kwargs)


def _restore(handlers: dict) -> None:
    """Put back the signal handlers `train` replaced."""
    for signum, handler in handlers.items():
        signal.signal(signum, handler)


def _rate(samples: int, t_start: float) -> float:
    return samples / max(time.perf_counter() - t_start, 1e-9)


def _close(writer, d: Dist) -> None:
    if writer is not None:
        writer.close()
    if d.world > 1:
        dist.barrier()
