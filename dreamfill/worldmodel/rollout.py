"""The world model running on its own: one step, one sampler and one priming for every user.

`eval-wm`'s horizons, the training log's free-running error and the dream (`dream.Dreamer`,
which subclasses `Rollout`) all step the model through this module, so what `eval-wm` scores
at h = T and h = dream is the dream's own rollout:

- priming (`Rollout.prime`): `nn.LSTM` over the true first samples of a filling (packed), then
  the first free x̂ drawn from its last prediction;
- one model step (`Rollout.lstm_step` + `Rollout.predict`): the gates from one matrix
  multiply of [h, x̂, a_n, t/T_s] with the LSTM's own weights [W_hh | W_ih] (laid side by side,
  gate rows in (f, i, o, g) order; the model's own layout is untouched), PyTorch's LSTM
  equations, the MDN head `WorldModel.mixture`, a draw by `sample_mixture` at κ, and
  `ObsCoding.next_obs` (absolute or residual), held to the sensors' range (`signals.OBS_LOW`
  … `OBS_HIGH`), as a sensor saturates and the field clips what it reports: the dream shows
  what a machine's sensors can read, and a sample from a mixture's tail cannot carry the LSTM
  beyond anything it was trained on;
- the random numbers from `draw_noise` (uniforms, then normals, from one generator).

`precision="bfloat16"` runs the multiply in bf16 with split hi/lo weights (`GateLinear`).
"""

from __future__ import annotations

import functools
import warnings

import numpy as np
import torch
from torch.nn.utils.rnn import pack_padded_sequence

from dreamfill.dataset import Normalizer
from dreamfill.errors import ConfigError
from dreamfill.worldmodel.model import (
    MASS_INDEX,
    N_INPUTS,
    N_TARGETS,
    Mixture,
    WorldModel,
    draw_noise,
    sample_mixture,
)

PRECISIONS = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def check_rollout_precision(precision: str) -> None:
    """A ConfigError unless `precision` is one of `PRECISIONS` (the dream's and train-agent's
    check, made before anything is built or written)."""
    if precision not in PRECISIONS:
        raise ConfigError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")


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
    if torch.compiler.is_compiling():  # out= into a strided view does not trace; fused anyway
        h_out.copy_(torch.tanh(c_next) * o)
    else:
        torch.tanh(c_next, out=h_out).mul_(o)
    return c_next


@functools.cache
def onednn_bf16() -> bool:
    """Whether this CPU takes oneDNN's packed bfloat16 linear (AVX-512 BW/VL/DQ or
    AVX-NE-CONVERT; on an AVX2-only CPU such as many AMD EPYCs oneDNN refuses to pack the
    weight, and the plain bf16 `F.linear` takes the same bf16 inputs and weights, about 15×
    slower than float32 there)."""
    if not torch.backends.mkldnn.is_available():
        return False
    try:
        torch.ops.mkldnn._reorder_linear_weight(torch.zeros(8, 8, dtype=torch.bfloat16), 1)
    except RuntimeError:
        return False
    return True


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
    `pack=False` keeps the weight unpacked (a plain `F.linear`), for a `torch.compile`d step:
    inductor lowers only frozen constants to the packed kernels, and picks its own.
    """

    def __init__(
        self,
        weight: torch.Tensor,
        bias: torch.Tensor,
        dtype: torch.dtype,
        split: bool | None = None,
        pack: bool = True,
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
        cpu = weight.device.type == "cpu" and pack
        if cpu and dtype == torch.float32 and hasattr(torch.ops.mkl, "_mkl_linear"):
            self.kind = "mkl"
        elif cpu and dtype == torch.bfloat16 and onednn_bf16():
            self.kind = "onednn"
        else:
            self.kind = "plain"
        if cpu and self.kind == "plain" and dtype == torch.bfloat16:
            warnings.warn(
                "bfloat16 dreams on this CPU: oneDNN cannot pack bfloat16 weights without "
                "AVX-512, so the multiply runs on PyTorch's plain bfloat16 kernel, several "
                "times slower than float32 (precision='float32' is the faster choice here)",
                stacklevel=2,
            )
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
        if torch.compiler.is_compiling():
            # A graph makes its own (fused): looking the buffer up would guard on the cache,
            # and the call after the one that filled it would compile again.
            one = x.new_ones(n, 1)
            return torch.cat([x, one, x, one], 1).to(self.dtype)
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


class Rollout:
    """A world model stepping on its own predictions, in normalised space (see the module doc).

    The model input of a step lives in one buffer [N, H + 10] = [h, x̂, a_n, t/T_s]
    (`buffer`); `lstm_step` writes the new h into it and returns the new c; `predict` turns
    h into the next x̂ and m̂. `pack=False` leaves the gates' weight unpacked (`GateLinear`):
    a `torch.compile`d step (the dream's `compile=True`) picks its own matrix multiply.
    """

    def __init__(
        self,
        model: WorldModel,
        normalizer: Normalizer,
        kappa: float,
        precision: str = "float32",
        pack: bool = True,
    ) -> None:
        check_rollout_precision(precision)
        self.model = model.eval()
        self.normalizer = normalizer
        self.kappa = float(kappa)
        self.precision = precision
        self.device = model.head.weight.device
        self.hidden_size = model.hidden_size
        lstm = model.lstm
        with torch.no_grad():
            # [W_hh | W_ih] so that [h, x̂, a_n, t/T_s] @ weightᵀ gives the gates.
            order = gate_order(self.hidden_size).to(self.device)
            weight = torch.cat([lstm.weight_hh_l0, lstm.weight_ih_l0], 1)[order]
            bias = (lstm.bias_ih_l0 + lstm.bias_hh_l0)[order]
            self.gates = GateLinear(weight, bias, PRECISIONS[precision], pack=pack)
        self._coding = normalizer.obs_coding(model.config.residual, self.device)
        self._range = normalizer.obs_bounds(self.device)

    # --- priming ---------------------------------------------------------------------------

    @torch.no_grad()
    def prime(
        self, inputs: torch.Tensor, lengths: np.ndarray
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, Mixture]:
        """Read true samples: inputs [F, P, 10] (normalised, padded past `lengths` [F]).

        Returns (h, c) [F, H] after each filling's last true sample, that sample's x [F, 6]
        and the model's prediction (a mixture [F, ...]) of the next sample.
        """
        lengths_t = torch.as_tensor(np.asarray(lengths), dtype=torch.int64)
        packed = pack_padded_sequence(inputs, lengths_t, batch_first=True, enforce_sorted=False)
        _, (h, c) = self.model.lstm(packed)
        mix = self.model.mixture(h[0])
        rows = torch.arange(inputs.shape[0], device=inputs.device)
        x_last = inputs[rows, (lengths_t - 1).to(inputs.device), :MASS_INDEX]
        return h[0], c[0], x_last, mix

    def first(
        self, x_last: torch.Tensor, mix: Mixture, u: torch.Tensor | None, eps: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The first free x̂ [F, 6] and m̂ [F] from `prime`'s last sample and prediction."""
        y = sample_mixture(mix, self.kappa, u, eps)
        return self._next_obs(x_last, y), y[:, MASS_INDEX]

    # --- one model step -------------------------------------------------------------------

    def buffer(self, n: int) -> torch.Tensor:
        """An empty step input [n, H + 10]: [h, x̂, a_n, t/T_s]."""
        return torch.empty(n, self.hidden_size + N_INPUTS, device=self.device)

    def lstm_step(self, inputs: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """One LSTM step on the buffer `inputs`: the new h overwrites inputs[:, :H]; returns
        the new c."""
        # bfloat16 gates are widened first: σ(f) multiplies c at every step, so rounding it to
        # bfloat16 would compound over a dream.
        gates = self.gates(inputs).to(torch.float32)
        return lstm_gates(gates, c, inputs[:, : self.hidden_size])

    def predict(
        self,
        h: torch.Tensor,
        x: torch.Tensor,
        u: torch.Tensor | None,
        eps: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor, Mixture]:
        """The next x̂ [N, 6], m̂ [N] (drawn at κ) and the mixture, from the new h and x̂."""
        mix = self.model.mixture(h)
        y = sample_mixture(mix, self.kappa, u, eps)
        return self._next_obs(x, y), y[:, MASS_INDEX], mix

    def _next_obs(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """x̂_{t+1} [N, 6] from x̂_t and a draw y [N, 7], within the sensors' range (NaN and
        inf pass through: a model that produces them is broken, and the dream says so)."""
        x_next = self._coding.next_obs(x, y[:, :MASS_INDEX])
        return torch.where(x_next.isfinite(), x_next.clamp(*self._range), x_next)

    def noise(
        self, steps: int, n: int, generator: torch.Generator | None
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Random numbers for `steps` model steps of n rollouts (None at κ = 0)."""
        if self.kappa == 0:
            return None
        return draw_noise((steps, n), N_TARGETS, generator, self.device)

    def act_inputs(self, actions: torch.Tensor) -> torch.Tensor:
        """Commands [..., 3] in signal units → the model's normalised actions."""
        mean = torch.tensor(self.normalizer.act_mean, device=actions.device)
        std = torch.tensor(self.normalizer.act_std, device=actions.device)
        return (actions - mean) / std


def mixture_mean(mix: Mixture) -> torch.Tensor:
    """The mixture's mean Σ π_j μ_j [..., K] (at temperature 1): the ensemble's prediction."""
    return (torch.softmax(mix.pi_logits, -1)[..., None] * mix.mu).sum(-2)
