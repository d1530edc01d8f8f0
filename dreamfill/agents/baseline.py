"""`baseline`: the imitation-learning controller of Fig. 9 (§5.3).

A 1-D CNN over the last WINDOW = 16 samples of five inputs (theta_tilt, theta_lift, f_tilt,
f_lift, v), with three output channels, flattened, and one fully connected layer to the three
commands (u_tilt, u_lift in [-1, 1] by tanh; u_throttle in [0, 1] by a sigmoid). Trained by
regression (mean squared error) on the operator's commands of an imitation set (fills
Parquet), split 95/5 by filling; the held-out loss chooses the saved epoch.

At a filling's start the window holds fewer than 16 samples: it is filled with the first
sample (during training exactly as in `BaselineController.act`). As a controller its carry is
the window [n, 16, 5] and the number of samples seen [n]; it acts at every tick (hold 1) from
the penetration sample on.
"""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import polars as pl
import torch
from torch import nn
from tqdm import tqdm

from dreamfill import savedmodel
from dreamfill.agents.config import ILConfig as ILConfig  # re-exported
from dreamfill.dataset import fingerprint, split_fills
from dreamfill.errors import CheckpointError, ConfigError
from dreamfill.logs.fills import read_fills
from dreamfill.signals import ACTIONS, OBSERVATIONS

INPUTS = ("theta_tilt", "theta_lift", "f_tilt", "f_lift", "v")
"""The CNN's inputs, in order (Fig. 9)."""
INPUT_INDEX = np.array([OBSERVATIONS.index(name) for name in INPUTS])
WEIGHTS = "weights.pt"
CURVES = "curves.csv"
KINDS = ("baseline", "baseline_rl")


class CNNPolicy(nn.Module):
    """Fig. 9: Conv1d(5 → 3) → flatten → Linear → (tanh, tanh, sigmoid)."""

    def __init__(self, config: ILConfig) -> None:
        super().__init__()
        if config.kernel > config.window:
            raise ConfigError(f"kernel {config.kernel} is wider than the window {config.window}")
        self.config = config
        self.conv = nn.Conv1d(len(INPUTS), config.channels, config.kernel)
        self.fc = nn.Linear(config.channels * (config.window - config.kernel + 1), len(ACTIONS))
        self.register_buffer("mean", torch.zeros(len(INPUTS)))
        self.register_buffer("std", torch.ones(len(INPUTS)))

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        """Commands [B, 3] for windows [B, window, 5] in signal units (oldest first)."""
        x = ((window - self.mean) / self.std).transpose(1, 2)
        z = torch.relu(self.conv(x)).flatten(1)
        y = self.fc(z)
        return torch.cat([torch.tanh(y[:, :2]), torch.sigmoid(y[:, 2:])], 1)


def windows_of(obs: np.ndarray, window: int) -> np.ndarray:
    """Every window [n, window, 5] of one filling's observations [n, 6], the start padded with
    the first sample (what the controller sees at each of the filling's samples)."""
    n = len(obs)
    idx = np.arange(n)[:, None] - (window - 1) + np.arange(window)[None, :]
    return np.asarray(obs, dtype=np.float32)[:, INPUT_INDEX][np.maximum(idx, 0)]


def _fill_arrays(fills: pl.DataFrame) -> list[tuple[np.ndarray, np.ndarray]]:
    return [
        (
            g.sort("t").select(list(OBSERVATIONS)).to_numpy().astype(np.float32),
            g.sort("t").select(list(ACTIONS)).to_numpy().astype(np.float32),
        )
        for _, g in fills.group_by("fill_id", maintain_order=True)
    ]


def make_windows(fills: pl.DataFrame, window: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Training pairs of a fills table: windows [N, window, 5] and commands [N, 3]."""
    pairs = _fill_arrays(fills)
    x = np.concatenate([windows_of(o, window) for o, _ in pairs])
    y = np.concatenate([a for _, a in pairs])
    return torch.from_numpy(x), torch.from_numpy(y)


class ILCarry(NamedTuple):
    """The baseline's state for n machines."""

    window: np.ndarray
    """[n, window, 5] float32 latest samples of the inputs, oldest first."""
    seen: np.ndarray
    """[n] int64 samples seen this filling."""


class BaselineController:
    """The CNN as a `dreamfill.controller.Controller` (hold 1, no entry program)."""

    hold = 1
    entry = None

    def __init__(self, net: CNNPolicy, name: str = "baseline") -> None:
        self.net = net.eval()
        self.name = name
        self.window = net.config.window

    def initial(self, n: int) -> ILCarry:
        return ILCarry(
            np.zeros((n, self.window, len(INPUTS)), dtype=np.float32), np.zeros(n, dtype=np.int64)
        )

    def act(self, carry: ILCarry, obs: np.ndarray) -> tuple[ILCarry, np.ndarray]:
        x = np.asarray(obs, dtype=np.float32)[:, INPUT_INDEX]
        shifted = np.concatenate([carry.window[:, 1:], x[:, None]], axis=1)
        first = carry.seen == 0
        window = np.where(first[:, None, None], x[:, None, :], shifted)
        with torch.no_grad():
            action = self.net(torch.from_numpy(window)).numpy()
        return ILCarry(window, carry.seen + 1), action


class ILResult(NamedTuple):
    """What `train_il` did."""

    directory: Path
    train_loss: float
    """MSE on the training windows at the saved epoch."""
    test_loss: float
    """Held-out MSE (5 % of the fillings) at the saved epoch."""
    first_loss: float
    """Training MSE before the first gradient step."""
    epochs: int
    seconds: float


def _mse(net: CNNPolicy, x: torch.Tensor, y: torch.Tensor) -> float:
    with torch.no_grad():
        return float(nn.functional.mse_loss(net(x), y)) if len(x) else float("nan")


def fit_cnn(
    net: CNNPolicy,
    x: torch.Tensor,
    y: torch.Tensor,
    config: ILConfig,
    x_test: torch.Tensor | None = None,
    y_test: torch.Tensor | None = None,
    progress: bool = True,
) -> tuple[list[dict], dict]:
    """Adam on the MSE; returns the per-epoch curves and the best state (by held-out loss,
    or by training loss without a held-out set)."""
    gen = torch.Generator().manual_seed(config.seed)
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    curves, best, best_loss = [], None, float("inf")
    bar = tqdm(range(config.epochs), desc="train-il", unit="epoch", disable=not progress)
    for epoch in bar:
        net.train()
        order = torch.randperm(len(x), generator=gen)
        for start in range(0, len(x), config.batch_size):
            idx = order[start : start + config.batch_size]
            loss = nn.functional.mse_loss(net(x[idx]), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
        net.eval()
        row = {"epoch": epoch + 1, "train_loss": _mse(net, x, y)}
        row["test_loss"] = _mse(net, x_test, y_test) if x_test is not None else float("nan")
        curves.append(row)
        score = row["test_loss"] if x_test is not None and len(x_test) else row["train_loss"]
        if score < best_loss:
            best_loss = score
            best = {k: v.detach().clone() for k, v in net.state_dict().items()}
        bar.set_postfix(train=f"{row['train_loss']:.4f}", test=f"{row['test_loss']:.4f}")
    return curves, best or net.state_dict()


def train_il(
    data: str | Path | pl.DataFrame,
    out: str | Path,
    config: ILConfig = ILConfig(),
    overwrite: bool = False,
    progress: bool = True,
) -> ILResult:
    """Train the baseline on an imitation set and save it (kind `baseline`) to `out`."""
    t0 = time.perf_counter()
    savedmodel.check_writable(out, overwrite)
    fills = read_fills(data) if isinstance(data, str | Path) else data
    source = str(data) if isinstance(data, str | Path) else "<fills>"
    n_fills = fills["fill_id"].n_unique()
    if n_fills >= 2:
        train, test = split_fills(fills, config.test_fraction, seed=config.seed)
    else:
        train, test = fills, fills.clear()
    torch.manual_seed(config.seed)
    net = CNNPolicy(config)
    x, y = make_windows(train, config.window)
    flat = x.reshape(-1, len(INPUTS))
    net.mean.copy_(flat.mean(0))
    net.std.copy_(flat.std(0).clamp_min(1e-3))
    x_test, y_test = make_windows(test, config.window) if test.height else (None, None)
    first = _mse(net, x, y)
    curves, best = fit_cnn(net, x, y, config, x_test, y_test, progress)
    net.load_state_dict(best)
    net.eval()
    result_train, result_test = (
        _mse(net, x, y),
        (_mse(net, x_test, y_test) if x_test is not None else float("nan")),
    )
    extra = {
        "data": {"source": source, **fingerprint(fills)},
        "operators": sorted(fills["operator"].unique().to_list()),
        "materials": sorted(fills["material"].unique().to_list()),
        "train_loss": result_train,
        "test_loss": result_test,
        "first_loss": first,
        "n_train_fills": train["fill_id"].n_unique(),
        "n_test_fills": test["fill_id"].n_unique() if test.height else 0,
    }
    save_baseline(out, net, "baseline", extra, curves, overwrite=overwrite)
    return ILResult(
        Path(out), result_train, result_test, first, config.epochs, time.perf_counter() - t0
    )


def save_baseline(
    out: str | Path,
    net: CNNPolicy,
    kind: str,
    extra: dict,
    curves: list[dict] | None = None,
    train: dict | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a `baseline` or `baseline_rl` model directory (atomically)."""
    state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
    return savedmodel.save_model(
        out,
        kind,
        {"model": asdict(net.config), "train": train or {}},
        tensors={WEIGHTS: state},
        extra=extra,
        text_files={CURVES: savedmodel.csv_text(curves)} if curves else None,
        overwrite=overwrite,
    )


def load_cnn(directory: str | Path, kinds: tuple[str, ...] = KINDS) -> tuple[CNNPolicy, dict]:
    """The CNN of a `baseline`/`baseline_rl` directory and its meta.json."""
    directory = savedmodel.resolve(directory)
    meta = savedmodel.read_meta(directory, kinds)
    cfg_path = directory / savedmodel.CONFIG
    cfg = savedmodel.read_json(cfg_path)
    fields = savedmodel.config_field(cfg, "model", cfg_path, f"ILConfig's fields {ILConfig()}")
    try:
        config = ILConfig(**fields)
    except TypeError as err:
        raise CheckpointError(
            f"{cfg_path}: field 'model' must hold ILConfig's fields "
            f"{list(asdict(ILConfig()))} ({err})"
        ) from err
    net = savedmodel.load_state_dict(CNNPolicy(config), directory, WEIGHTS, str(cfg_path))
    return net.eval(), meta


def load_baseline(directory: str | Path) -> BaselineController:
    """A saved `baseline` or `baseline_rl` as a controller."""
    net, meta = load_cnn(directory)
    return BaselineController(net, name=meta["kind"])


def commands_over(controller: Any, obs: np.ndarray) -> np.ndarray:
    """The controller's commands [T, 3] over one filling's observations [T, 6] (one machine,
    acting at every sample from the first)."""
    carry = controller.initial(1)
    out = []
    for o in np.asarray(obs, dtype=np.float32):
        carry, a = controller.act(carry, o[None])
        out.append(np.asarray(a)[0])
    return np.stack(out)
