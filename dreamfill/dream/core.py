"""The dream itself (§4.3.2): primed LSTM state rolled forward by sampling the MDN, for N dreams.

`Dreamer` is shared by `DreamEnv` (N = 1) and `BatchedDreamEnv` (N dreams), so a single dream
and a batch of them run the same code. State is passed in and out as a `Dream` value.

One model step in normalised space: the model input is (x̂_t, a_n, t/T_s), exactly what
`Normalizer.inputs(decode_obs(x̂_t), a, t)` builds, since encode(decode(x̂)) = x̂; the LSTM gates
come from one matrix multiply of [h, x̂, a_n, t/T_s] with the LSTM's own weights
[W_hh | W_ih] (the weights of `WorldModel.forward`, laid side by side and with the gate rows
in (f, i, o, g) order; the model's own layout is untouched); the MDN head is
`WorldModel.mixture`. Dreams that have ended inside an agent step are frozen (their state stops
changing), so the 15-step inner loop needs no per-dream Python work.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch.nn.utils.rnn import pack_padded_sequence

from dreamfill.dataset import Normalizer
from dreamfill.errors import CheckpointError, ConfigError, UserError
from dreamfill.signals import ACTIONS, DT, OBSERVATIONS, T_LOAD_MAX, THETA_TILT_EXIT
from dreamfill.worldmodel.checkpoint import load_checkpoint
from dreamfill.worldmodel.model import MASS_INDEX, N_INPUTS, N_TARGETS, Mixture, WorldModel

from .kernels import fused_lstm_cell
from .priming import PrimingSet

K_MAX = round(T_LOAD_MAX / DT)
"""Model steps from the first loading sample to the time limit (22.5 s / 15 ms = 1 500)."""
THETA_TILT = OBSERVATIONS.index("theta_tilt")
PRECISIONS = {"float32": torch.float32, "bfloat16": torch.bfloat16}


class DreamError(UserError, ValueError):
    """A dream that cannot go on: a bad action, or a world model that produced NaN/inf."""


class Dream(NamedTuple):
    """State of N dreams. All tensors on the model's device."""

    x: torch.Tensor
    """[N, 6] normalised predicted observation x̂."""
    h: torch.Tensor
    """[N, H] LSTM hidden state (float32)."""
    c: torch.Tensor
    """[N, H] LSTM cell state (float32)."""
    m: torch.Tensor
    """[N] normalised final-mass prediction m̂ of the latest model step."""
    k: torch.Tensor
    """[N] int64 model steps since the first loading sample: x̂ is at t = k·DT."""


class Noise(NamedTuple):
    """Random numbers for a run of model steps, drawn up front so the inner loop draws none."""

    u: torch.Tensor
    """[S, N, 1] uniforms choosing the mixture component (inverse CDF)."""
    eps: torch.Tensor
    """[S, N, K] standard normals for the Gaussian."""


def load_world(
    model: str | Path | WorldModel | object,
    normalizer: Normalizer | None = None,
    device: str | torch.device | None = None,
) -> tuple[WorldModel, Normalizer, str]:
    """The world model and its normalisation from a checkpoint directory or loaded objects.

    `model` is a checkpoint directory, a loaded `Checkpoint` (anything with `.model` and
    `.normalizer`), or a `WorldModel` together with `normalizer`. A directory is loaded onto
    `device` (CUDA when there is one, else CPU, if not given).
    """
    if isinstance(model, str | Path):
        dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
        ckpt = load_checkpoint(model, map_location=dev)
        world, norm, source = ckpt.model, ckpt.normalizer, str(model)
    elif isinstance(model, WorldModel):
        if normalizer is None:
            raise ConfigError("a loaded WorldModel needs its Normalizer: pass normalizer=...")
        world, norm, source = model, normalizer, "<loaded world model>"
    elif hasattr(model, "model") and hasattr(model, "normalizer"):
        world, norm = model.model, model.normalizer
        source = str(getattr(model, "directory", "<loaded checkpoint>"))
    else:
        raise ConfigError(
            "model must be a world-model checkpoint directory, a loaded Checkpoint or a "
            f"WorldModel, got {type(model).__name__}"
        )
    if world.lstm.input_size != N_INPUTS:
        raise CheckpointError(
            f"{source}: the world model takes {world.lstm.input_size} inputs, expected "
            f"{N_INPUTS} (observations {OBSERVATIONS}, actions {ACTIONS}, time)"
        )
    for field, values, names in (
        ("obs_mean", norm.obs_mean, OBSERVATIONS),
        ("obs_std", norm.obs_std, OBSERVATIONS),
        ("act_mean", norm.act_mean, ACTIONS),
        ("act_std", norm.act_std, ACTIONS),
    ):
        if len(values) != len(names):
            raise CheckpointError(
                f"{source}: normalizer field {field!r} has {len(values)} values, expected "
                f"{len(names)} (one per signal of {names})"
            )
    return world, norm, source


def sample_mixture(
    mixture: Mixture, kappa: float, u: torch.Tensor | None, eps: torch.Tensor | None
) -> torch.Tensor:
    """Draw y [N, K] from the mixture at temperature κ with given uniforms u and normals eps.

    The same distribution as `worldmodel.sample` (π logits / κ, σ·√κ; κ = 0 gives the mean of
    the most probable component), with the component picked by inverse CDF from u so the random
    numbers can be drawn up front and the whole draw is plain tensor arithmetic.
    """
    pi_logits, mu, log_sigma = mixture
    if kappa == 0:
        idx = pi_logits.argmax(-1)
    else:
        cdf = torch.softmax(pi_logits / kappa, dim=-1).cumsum(-1)
        idx = (u > cdf[..., :-1]).sum(-1)
    gather = idx[:, None, None].expand(-1, 1, mu.shape[-1])
    mean = mu.gather(1, gather).squeeze(1)
    if kappa == 0:
        return mean
    std = log_sigma.gather(1, gather).squeeze(1).exp() * math.sqrt(kappa)
    return mean + std * eps


def gate_order(hidden: int) -> torch.Tensor:
    """Rows of PyTorch's gates (i, f, g, o) reordered to (f, i, o, g): one tanh at the end."""
    i, f, g, o = torch.arange(4 * hidden).chunk(4)
    return torch.cat([f, i, o, g])


def lstm_gates(gates: torch.Tensor, c: torch.Tensor, h_out: torch.Tensor) -> torch.Tensor:
    """LSTM cell arithmetic on float32 gates [N, 4H] in (f, i, o, g) order (overwritten).

    c' = σ(f)·c + σ(i)·tanh(g), h' = σ(o)·tanh(c'): PyTorch's LSTM equations, in as few
    passes over memory as eager ops allow. h' is written into `h_out`; c' is returned.
    """
    hidden = c.shape[1]
    sig = gates[:, : 3 * hidden].sigmoid_()
    f, i, o = sig[:, :hidden], sig[:, hidden : 2 * hidden], sig[:, 2 * hidden :]
    g = gates[:, 3 * hidden :].tanh_()
    c_next = torch.addcmul(f * c, i, g)
    torch.tanh(c_next, out=h_out).mul_(o)
    return c_next


class GateLinear:
    """x @ Wᵀ + b for the LSTM gates, with W packed once per batch size for the CPU's GEMM.

    On CPU the weight is pre-packed (MKL for float32, oneDNN for bfloat16, the layouts
    `torch.compile(freezing=True)` would use): re-packing W at every model step costs about a
    fifth of the multiply at N = 256. Elsewhere (CUDA) it is a plain `F.linear`.

    bfloat16 keeps the weights to about 16 significant bits, not 8: [W | b] is split into
    hi = bf16([W | b]) and lo = bf16([W | b] − hi), and one multiply of [x, 1, x, 1] with
    [hi | lo] (twice the columns) sums both. Plain bf16 weights change the dream: rounding them
    alone (float32 arithmetic otherwise) lengthened 4 000 paper-preset dreams by 4.0 % and
    raised their mass by 2.1 %, because the model predicts absolute observations and each
    step's small increment is the difference of large gate terms. The multiply's inputs and
    output stay bf16 (about 8 bits, unbiased enough: see the agreement benchmark).
    `split=False` gives the plain bf16 weights (faster, for measuring what the split costs).
    """

    def __init__(
        self,
        weight: torch.Tensor,
        bias: torch.Tensor,
        dtype: torch.dtype,
        split: bool | None = None,
    ) -> None:
        self.dtype = dtype
        self.split = dtype == torch.bfloat16 if split is None else split
        if self.split and dtype != torch.bfloat16:
            raise ValueError("split weights are for bfloat16 only")
        if self.split:
            full = torch.cat([weight.detach(), bias.detach()[:, None]], 1).float()
            hi = full.to(dtype)
            lo = (full - hi.float()).to(dtype)
            self.weight = torch.cat([hi, lo], 1).contiguous()
            self.bias = None
        else:
            self.weight = weight.detach().to(dtype).contiguous()
            self.bias = bias.detach().to(dtype).contiguous()
        cpu = weight.device.type == "cpu"
        if cpu and dtype == torch.float32 and hasattr(torch.ops.mkl, "_mkl_linear"):
            self.kind = "mkl"
        elif cpu and dtype == torch.bfloat16 and torch.backends.mkldnn.is_available():
            self.kind = "onednn"
        else:
            self.kind = "plain"
        self._packed: dict[int, torch.Tensor] = {}
        self._split_in: dict[int, torch.Tensor] = {}

    def packed(self, n: int) -> torch.Tensor:
        """The weight packed for batch size n (made on first use)."""
        if n not in self._packed:
            if self.kind == "mkl":
                self._packed[n] = torch.ops.mkl._mkl_reorder_linear_weight(self.weight, n)
            else:
                self._packed[n] = torch.ops.mkldnn._reorder_linear_weight(self.weight, n)
        return self._packed[n]

    def _split_input(self, x: torch.Tensor) -> torch.Tensor:
        """[x, 1, x, 1] in bf16, in a buffer kept per batch size (its ones written once)."""
        n, k = x.shape
        buf = self._split_in.get(n)
        if buf is None or buf.device != x.device:
            buf = torch.ones(n, 2 * (k + 1), dtype=self.dtype, device=x.device)
            self._split_in[n] = buf
        buf[:, :k] = x
        buf[:, k + 1 : 2 * k + 1] = buf[:, :k]
        return buf

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        x = self._split_input(x) if self.split else x.to(self.dtype)
        n = x.shape[0]
        if self.kind == "mkl":
            return torch.ops.mkl._mkl_linear(x, self.packed(n), self.weight, self.bias, n)
        if self.kind == "onednn":
            return torch.ops.mkldnn._linear_pointwise(x, self.packed(n), self.bias, "none", [], "")
        return torch.nn.functional.linear(x, self.weight, self.bias)


class Dreamer:
    """N dreams of one world model: priming, model steps, agent steps.

    `precision` "bfloat16" runs the LSTM's matrix multiply in bfloat16 (AMX on recent Intel
    CPUs); state, gates arithmetic, the MDN head and sampling stay float32. `compile` fuses the
    MDN head, sampling and end tests with `torch.compile` and, on CPU, the gate arithmetic
    with the C++ cell of `kernels` (needs a C++ compiler; the first steps compile, later runs
    reuse the on-disk caches).
    """

    def __init__(
        self,
        model: WorldModel,
        normalizer: Normalizer,
        priming: PrimingSet,
        kappa: float,
        source: str = "<world model>",
        precision: str = "float32",
        compile: bool = False,
    ) -> None:
        if not (isinstance(kappa, int | float) and math.isfinite(kappa) and kappa >= 0):
            raise ConfigError(f"temperature kappa must be a finite number >= 0, got {kappa!r}")
        if precision not in PRECISIONS:
            raise ConfigError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
        self.model = model.eval()
        self.normalizer = normalizer
        self.priming = priming
        self.kappa = float(kappa)
        self.source = source
        self.precision = precision
        self.device = model.head.weight.device
        self.hidden_size = model.hidden_size
        lstm = model.lstm
        with torch.no_grad():
            # [W_hh | W_ih] so that [h, x̂, a_n, t/T_s] @ weightᵀ gives the gates.
            order = gate_order(self.hidden_size).to(self.device)
            weight = torch.cat([lstm.weight_hh_l0, lstm.weight_ih_l0], 1)[order]
            bias = (lstm.bias_ih_l0 + lstm.bias_hh_l0)[order]
            self.gates = GateLinear(weight, bias, PRECISIONS[precision])
        self._act_mean = torch.tensor(normalizer.act_mean, device=self.device)
        self._act_std = torch.tensor(normalizer.act_std, device=self.device)
        self._tilt_std = float(normalizer.obs_std[THETA_TILT])
        self._tilt_mean = float(normalizer.obs_mean[THETA_TILT])
        self._time_step = DT / normalizer.time_scale
        try:
            self._coding = normalizer.obs_coding(model.config.residual, self.device)
        except CheckpointError as err:
            raise CheckpointError(f"{source}: {err}") from err
        n_fills, hidden = len(priming), self.hidden_size
        # Priming is deterministic (true signals, no sampling): each filling is primed once.
        self._primed = torch.zeros(n_fills, dtype=torch.bool)
        self._cache_h = torch.zeros(n_fills, hidden, device=self.device)
        self._cache_c = torch.zeros(n_fills, hidden, device=self.device)
        self._cache_x = torch.zeros(n_fills, MASS_INDEX, device=self.device)
        m = model.config.n_mixtures
        self._cache_pi = torch.zeros(n_fills, m, device=self.device)
        self._cache_mu = torch.zeros(n_fills, m, N_TARGETS, device=self.device)
        self._cache_ls = torch.zeros(n_fills, m, N_TARGETS, device=self.device)
        # What compiling pays for is the many small ops of the head and sampling; the gates'
        # multiply is one packed GEMM call and their arithmetic a few in-place passes
        # (inductor's fused version of those measured slower than eager on this CPU).
        self._head = self._head_and_sample
        self._cell = lstm_gates
        if compile:
            self._head = torch.compile(self._head_and_sample, dynamic=False)
            if self.device.type == "cpu":
                self._cell = fused_lstm_cell()  # one pass, widens bfloat16 gates as it reads

    # --- priming -------------------------------------------------------------------------

    @torch.no_grad()
    def _prime(self, fills: np.ndarray) -> None:
        """Run the LSTM over the priming samples of fillings not primed yet (one batch)."""
        todo = np.unique(fills)
        todo = todo[~self._primed[torch.from_numpy(todo)].numpy()]
        if todo.size == 0:
            return
        index = torch.from_numpy(todo).to(self.device)
        lengths = torch.from_numpy(self.priming.lengths[todo])
        packed = pack_padded_sequence(
            self.priming.inputs[index], lengths, batch_first=True, enforce_sorted=False
        )
        _, (h, c) = self.model.lstm(packed)
        mix = self.model.mixture(h[0])
        self._cache_h[index], self._cache_c[index] = h[0], c[0]
        last = (lengths - 1).to(self.device)
        self._cache_x[index] = self.priming.inputs[index, last, :MASS_INDEX]
        self._cache_pi[index], self._cache_mu[index], self._cache_ls[index] = mix
        self._primed[torch.from_numpy(todo)] = True

    @torch.no_grad()
    def start(self, fills: np.ndarray, noise: Noise | None) -> Dream:
        """Dreams primed on the given fillings (positions in the priming set).

        The LSTM has read the filling's first P samples (t = 0 … (P−1)·DT); x̂ is drawn from
        its prediction for t = P·DT (from the last primed sample, for a residual model), where
        the dream continues.
        """
        fills = np.asarray(fills, dtype=np.int64)
        self._prime(fills)
        index = torch.from_numpy(fills).to(self.device)
        mix = Mixture(self._cache_pi[index], self._cache_mu[index], self._cache_ls[index])
        u, eps = (noise.u[0], noise.eps[0]) if noise is not None else (None, None)
        y = sample_mixture(mix, self.kappa, u, eps)
        k = torch.from_numpy(self.priming.lengths[fills]).to(self.device)
        # Fresh dense tensors: the same strides as the model step returns (no recompiles).
        x_next = self._coding.next_obs(self._cache_x[index], y[:, :MASS_INDEX])
        x = y.new_empty(len(fills), MASS_INDEX).copy_(x_next)
        m = y.new_empty(len(fills)).copy_(y[:, MASS_INDEX])
        dream = Dream(x, self._cache_h[index], self._cache_c[index], m, k)
        self.check_finite(dream, fills)
        return dream

    # --- dreaming ------------------------------------------------------------------------

    def noise(self, steps: int, n: int, generator: torch.Generator | None) -> Noise | None:
        """Random numbers for `steps` model steps of n dreams (None at κ = 0: nothing random)."""
        if self.kappa == 0:
            return None
        u = torch.rand(steps, n, 1, generator=generator, device=self.device)
        eps = torch.randn(steps, n, N_TARGETS, generator=generator, device=self.device)
        return Noise(u, eps)

    def _head_and_sample(self, h, x, m, k, done, u, eps):
        """MDN head on the new h, sampling at κ, freezing of ended dreams, end tests."""
        y = sample_mixture(self.model.mixture(h), self.kappa, u, eps)
        alive = ~done
        x = torch.where(alive[:, None], self._coding.next_obs(x, y[:, :MASS_INDEX]), x)
        m = torch.where(alive, y[:, MASS_INDEX], m)
        k = k + alive
        theta_tilt = x[:, THETA_TILT] * self._tilt_std + self._tilt_mean  # decoded, deg
        exited = alive & (theta_tilt >= THETA_TILT_EXIT)
        limited = alive & ~exited & (k >= K_MAX)
        return x, m, k, done | exited | limited, exited, limited

    @torch.no_grad()
    def act(
        self, dream: Dream, action: torch.Tensor, noise: Noise | None, steps: int
    ) -> tuple[Dream, torch.Tensor, torch.Tensor]:
        """Hold `action` [N, 3] (signal units, already checked) for `steps` model steps.

        Returns the new dreams and, per dream, whether x̂ reached the exit tilt angle
        (terminated) or the time limit (truncated) during these steps. Dreams that end are
        frozen for the rest of the steps.
        """
        n, hidden = action.shape[0], self.hidden_size
        x, h, c, m, k = dream
        # The model input [h, x̂, a_n, t/T_s] lives in one buffer: the cell writes h into it.
        inputs = torch.empty(n, hidden + N_INPUTS, device=self.device)
        h = inputs[:, :hidden]
        h.copy_(dream.h)
        inputs[:, hidden : hidden + MASS_INDEX] = x
        inputs[:, hidden + MASS_INDEX : -1] = (action - self._act_mean) / self._act_std
        done = torch.zeros(n, dtype=torch.bool, device=self.device)
        exited, limited = done.clone(), done.clone()
        frozen = None
        for s in range(steps):
            u, eps = (noise.u[s], noise.eps[s]) if noise is not None else (None, None)
            inputs[:, -1] = k * self._time_step
            gates = self.gates(inputs)
            if self._cell is lstm_gates:
                # bfloat16 gates are widened first: σ(f) multiplies c at every step, so
                # rounding it to bfloat16 would compound over a dream.
                gates = gates.to(torch.float32)
            if frozen is not None:
                kept_h, kept_c = h[frozen], c[frozen]
            c = self._cell(gates, c, h)
            if frozen is not None:
                h[frozen], c[frozen] = kept_h, kept_c
            x, m, k, done, ex, lim = self._head(h, x, m, k, done, u, eps)
            inputs[:, hidden : hidden + MASS_INDEX] = x
            exited |= ex
            limited |= lim
            if bool((ex | lim).any()):  # rare: index the ended dreams, do not mask all
                frozen = torch.nonzero(done)[:, 0]
        return Dream(x, h.clone(), c, m, k), exited, limited

    def check_finite(self, dream: Dream, fills: np.ndarray) -> None:
        """Raise DreamError if any dream holds NaN or inf (never hand garbage to the agent)."""
        ok = torch.isfinite(dream.x).all(1) & torch.isfinite(dream.m)
        ok &= torch.isfinite(dream.c).all(1)
        if bool(ok.all()):
            return
        bad = np.flatnonzero((~ok).cpu().numpy())
        ids = self.priming.fill_ids[np.asarray(fills)[bad]]
        raise DreamError(
            f"{self.source}: the world model produced NaN or inf in dream(s) {bad[:10].tolist()} "
            f"(primed on fill_id {ids[:10].tolist()}, at model step "
            f"{dream.k[bad].cpu().numpy()[:10].tolist()}); the checkpoint is unusable for dreaming"
        )

    def observation(self, dream: Dream) -> np.ndarray:
        """z = (x̂, h, c) [N, 6 + 2H] float32 for the agent (§4.3.2)."""
        return torch.cat([dream.x, dream.h, dream.c], 1).to(torch.float32).cpu().numpy()

    def mass_kg(self, dream: Dream) -> np.ndarray:
        """Predicted final mass m̂ [kg] of each dream."""
        return self.normalizer.decode_mass(dream.m).cpu().numpy().astype(np.float64)
