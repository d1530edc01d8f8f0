"""The dream itself (§4.3.2): primed LSTM state rolled forward by sampling the MDN, for N dreams.

`Dreamer` is shared by `DreamEnv` (N = 1) and `BatchedDreamEnv` (N dreams), so a single dream
and a batch of them run the same code. State is passed in and out as a `Dream` value.

A `Dreamer` is the world model's own `worldmodel.rollout.Rollout` (priming, model step,
sampler: the code `eval-wm` scores at h = T and h = dream) plus what makes it an episode: the
priming set, the cycle's ends on x̂ (the exit tilt angle, stuck for lack of progress with
`cycle.progress_step`'s markers carried in the `Dream` from the primed samples on, the time
limit), and freezing. One model step in normalised space:
the model input is (x̂_t, a_n, t/T_s), exactly what `Normalizer.inputs(decode_obs(x̂_t), a, t)`
builds, since encode(decode(x̂)) = x̂. Dreams that have ended inside an agent step are frozen
(their state stops changing), so the 15-step inner loop needs no per-dream Python work.

Ensembles: with K world models (`members`), every dream follows one member, chosen when it
starts, and all K read the same dream (the followed member's x̂ and the commands), so at every
model step their one-step predictions can be compared: the disagreement is the standard
deviation across members of each member's mixture mean, in normalised units, averaged over
the six observations (`Dream.dx`) and for the mass (`Dream.dm`), the largest over the model
steps of the latest agent step. K members cost about K times one member.

The mass a dream reports (`Dream.m`, the reward's m̂) is the followed member's (`mass =
"followed"`) or the mean of every member's m̂ on the same dream (`mass = "mean"`): a policy
then earns its reward only where all the members' mass heads agree it has filled, and where
the members err in different directions their errors partly cancel (where they share a bias,
the mean has it too: README, "Which dreams judge").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from dreamfill.cycle import LOAD_STEPS_MAX, ended_by_count, progress_step, reached_exit
from dreamfill.dataset import Normalizer
from dreamfill.errors import CheckpointError, ConfigError, UserError
from dreamfill.signals import ACTIONS, DT, OBSERVATIONS
from dreamfill.worldmodel.checkpoint import load_ensemble
from dreamfill.worldmodel.model import MASS_INDEX, N_INPUTS, N_TARGETS, Mixture, WorldModel
from dreamfill.worldmodel.rollout import Rollout, check_rollout_precision, mixture_mean

from .priming import PrimingSet

MASS_RULES = ("followed", "mean")
"""Which m̂ a dream of an ensemble reports (see the module doc)."""

K_MAX = LOAD_STEPS_MAX
"""Model steps from the first loading sample to the time limit (the cycle's 1 500)."""
PRIME_BATCH = 256
"""Fillings primed together when a dream starts on one not primed yet (`Dreamer._prime`)."""
THETA_TILT = OBSERVATIONS.index("theta_tilt")
THETA_LIFT = OBSERVATIONS.index("theta_lift")
V = OBSERVATIONS.index("v")


def require_cpp_compiler() -> None:
    """A ConfigError unless torch.compile finds a C++ compiler (`compile=True` on CPU)."""
    from torch._inductor.cpp_builder import get_cpp_compiler  # the search inductor makes

    try:
        get_cpp_compiler()
    except Exception as err:  # inductor raises its own types, which vary between releases
        raise ConfigError(
            f"compile=True on CPU needs a C++ compiler for torch.compile ({err}); install one "
            "(g++, or name it in CXX) or dream with compile=False"
        ) from err


class DreamError(UserError, ValueError):
    """A dream that cannot go on: a bad action, or a world model that produced NaN/inf."""


class Dream(NamedTuple):
    """State of N dreams. All tensors on the model's device."""

    x: torch.Tensor
    """[N, 6] normalised predicted observation x̂."""
    h: torch.Tensor
    """[N, K·H] LSTM hidden state (float32) of each of the K ensemble members (K = 1: [N, H])."""
    c: torch.Tensor
    """[N, K·H] LSTM cell state (float32), laid out as h."""
    m: torch.Tensor
    """[N] normalised final-mass prediction m̂ of the latest model step."""
    k: torch.Tensor
    """[N] int64 model steps since the first loading sample: x̂ is at t = k·DT."""
    member: torch.Tensor
    """[N] int64 the ensemble member each dream follows (0 for one model)."""
    dx: torch.Tensor
    """[N] members' disagreement on x̂ (normalised units) over the latest agent step (0 for
    one model)."""
    dm: torch.Tensor
    """[N] members' disagreement on m̂ (normalised units), as dx."""
    marks: torch.Tensor
    """[N, 4] float32 the cycle's progress markers on x̂ (`cycle.progress_step`): best
    θ_lift and θ_tilt [deg], travel and the travel at the latest progress [m]."""
    k_progress: torch.Tensor
    """[N] int64 the model step of the latest progress (STUCK_STEPS later without: stuck)."""


class Noise(NamedTuple):
    """Random numbers for a run of model steps, drawn up front so the inner loop draws none."""

    u: torch.Tensor
    """[S, N, 1] uniforms choosing the mixture component (inverse CDF)."""
    eps: torch.Tensor
    """[S, N, K] standard normals for the Gaussian."""


def load_world(
    model: str | Path | WorldModel | Sequence[WorldModel] | object,
    normalizer: Normalizer | None = None,
    device: str | torch.device | None = None,
) -> tuple[list[WorldModel], Normalizer, str]:
    """The world model(s) and their normalisation from a checkpoint directory or loaded objects.

    `model` is a checkpoint directory (a `train-wm --ensemble K` directory gives its K
    members), a loaded `Checkpoint` (anything with `.model` and `.normalizer`), or a
    `WorldModel` (or a list of them: an ensemble) together with `normalizer`. A directory is
    loaded onto `device` (CUDA when there is one, else CPU, if not given).
    """
    if isinstance(model, str | Path):
        dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
        ckpts = load_ensemble(model, map_location=dev)
        worlds, norm, source = [c.model for c in ckpts], ckpts[0].normalizer, str(model)
    elif isinstance(model, WorldModel) or (
        isinstance(model, list | tuple) and model and all(isinstance(m, WorldModel) for m in model)
    ):
        if normalizer is None:
            raise ConfigError("a loaded WorldModel needs its Normalizer: pass normalizer=...")
        worlds = [model] if isinstance(model, WorldModel) else list(model)
        norm, source = normalizer, "<loaded world model>"
    elif hasattr(model, "model") and hasattr(model, "normalizer"):
        worlds, norm = [model.model], model.normalizer
        source = str(getattr(model, "directory", "<loaded checkpoint>"))
    else:
        raise ConfigError(
            "model must be a world-model checkpoint directory, a loaded Checkpoint or a "
            f"WorldModel (or a list of them), got {type(model).__name__}"
        )
    world = worlds[0]
    for other in worlds[1:]:
        if other.config.hidden_size != world.config.hidden_size or (
            other.config.residual != world.config.residual
        ):
            raise CheckpointError(
                f"{source}: ensemble members differ in hidden_size or residual "
                f"({other.config} against {world.config}); members must share the architecture"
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
    return worlds, norm, source


class Dreamer(Rollout):
    """N dreams of one world model (or of an ensemble): priming, model steps, agent steps.

    `model` is a `WorldModel` or a list of them (ensemble members sharing `normalizer`).
    `precision` "bfloat16" runs the LSTM's matrix multiply in bfloat16 (AMX on recent Intel
    CPUs); state, gates arithmetic, the MDN head and sampling stay float32. `compile` fuses an
    agent step's model steps whole with `torch.compile` (one member or all of an ensemble's;
    on CPU it needs a C++ compiler): about 7x fewer seconds per agent step for the quick
    preset's 16 dreams of one member, where eager time goes to launching ~110 small ops per
    model step. The first agent step of each
    batch size compiles (about 45-65 s on a fresh machine; a few seconds for a later process
    that finds inductor's on-disk cache). bfloat16 compiles too.
    """

    def __init__(
        self,
        model: WorldModel | Sequence[WorldModel],
        normalizer: Normalizer,
        priming: PrimingSet,
        kappa: float,
        source: str = "<world model>",
        precision: str = "float32",
        compile: bool = False,
        mass: str = "followed",
    ) -> None:
        if mass not in MASS_RULES:
            raise ConfigError(f"mass must be one of {list(MASS_RULES)}, got {mass!r}")
        if not (isinstance(kappa, int | float) and math.isfinite(kappa) and kappa >= 0):
            raise ConfigError(f"temperature kappa must be a finite number >= 0, got {kappa!r}")
        check_rollout_precision(precision)
        models = [model] if isinstance(model, WorldModel) else list(model)
        if compile and models[0].head.weight.device.type == "cpu":
            require_cpp_compiler()
        pack = not compile
        try:
            super().__init__(models[0], normalizer, kappa, precision, pack)
            others = [Rollout(m, normalizer, kappa, precision, pack) for m in models[1:]]
        except CheckpointError as err:
            raise CheckpointError(f"{source}: {err}") from err
        self.members: list[Rollout] = [self, *others]
        self.mean_mass = mass == "mean" and len(self.members) > 1
        self.priming = priming
        self.source = source
        self._act_mean = torch.tensor(normalizer.act_mean, device=self.device)
        self._act_std = torch.tensor(normalizer.act_std, device=self.device)
        cols = [THETA_LIFT, THETA_TILT, V]  # what the cycle's ends read, decoded
        std, mean = np.asarray(normalizer.obs_std), np.asarray(normalizer.obs_mean)
        self._ends_std = torch.tensor(std[cols], dtype=torch.float32, device=self.device)
        self._ends_mean = torch.tensor(mean[cols], dtype=torch.float32, device=self.device)
        self._ends_cols = cols
        self._time_step = DT / normalizer.time_scale
        n_fills, hidden, n_m = len(priming), self.hidden_size, len(models)
        # Priming is deterministic (true signals, no sampling): each filling is primed once.
        self._primed = torch.zeros(n_fills, dtype=torch.bool)
        self._cache_h = torch.zeros(n_fills, n_m * hidden, device=self.device)
        self._cache_c = torch.zeros(n_fills, n_m * hidden, device=self.device)
        self._cache_x = torch.zeros(n_fills, MASS_INDEX, device=self.device)
        self._cache_marks = torch.zeros(n_fills, 4, device=self.device)
        self._cache_kp = torch.zeros(n_fills, dtype=torch.int64, device=self.device)
        m = models[0].config.n_mixtures
        self._cache_pi = torch.zeros(n_fills, n_m, m, device=self.device)
        self._cache_mu = torch.zeros(n_fills, n_m, m, N_TARGETS, device=self.device)
        self._cache_ls = torch.zeros(n_fills, n_m, m, N_TARGETS, device=self.device)
        self._steps, self._ensemble_steps = self._model_steps, self._ensemble_model_steps
        if compile:
            self._steps = torch.compile(self._model_steps, dynamic=False, fullgraph=True)
            self._ensemble_steps = torch.compile(self._ensemble_model_steps, dynamic=False,
                                                 fullgraph=True)  # fmt: skip

    @property
    def n_members(self) -> int:
        """Ensemble members (1 for one world model)."""
        return len(self.members)

    # --- priming -------------------------------------------------------------------------

    @torch.no_grad()
    def _prime(self, fills: np.ndarray) -> None:
        """Run every member's LSTM over the priming samples of fillings not primed yet: those
        asked for, and with them the next unprimed ones up to PRIME_BATCH, since one batched
        pass costs about what one filling's costs (the progress markers step each sample)."""
        primed = self._primed.numpy()
        todo = np.unique(fills)
        todo = todo[~primed[todo]]
        if todo.size == 0:
            return
        more = np.setdiff1d(np.flatnonzero(~primed), todo)[: max(PRIME_BATCH - todo.size, 0)]
        todo = np.union1d(todo, more)
        index = torch.from_numpy(todo).to(self.device)
        hidden = self.hidden_size
        for j, member in enumerate(self.members):
            h, c, x_last, mix = member.prime(self.priming.inputs[index], self.priming.lengths[todo])
            cols = slice(j * hidden, (j + 1) * hidden)
            self._cache_h[index, cols], self._cache_c[index, cols] = h, c
            self._cache_x[index] = x_last
            self._cache_pi[index, j], self._cache_mu[index, j], self._cache_ls[index, j] = mix
        marks, kp = self._primed_progress(todo)
        self._cache_marks[index], self._cache_kp[index] = marks.to(self.device), kp.to(self.device)
        self._primed[torch.from_numpy(todo)] = True

    def _primed_progress(self, todo: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """The cycle's progress markers [F, 4] and latest progress step [F] after the true
        samples each dream is primed on, from the penetration sample on (as the cycle)."""
        obs = self.priming.inputs[torch.from_numpy(todo)][..., self._ends_cols].cpu()
        obs = obs * self._ends_std.cpu() + self._ends_mean.cpu()  # [F, P, (lift, tilt, v)]
        lengths = torch.from_numpy(self.priming.lengths[todo])
        lift, tilt = obs[:, 0, 0], obs[:, 0, 1]
        marks = (lift, tilt, torch.zeros_like(lift), torch.zeros_like(lift))
        kp = torch.zeros(len(todo), dtype=torch.int64)
        for j in range(1, obs.shape[1]):
            live = j < lengths
            moved, *new = progress_step(*marks, obs[:, j, 0], obs[:, j, 1], obs[:, j, 2], DT)
            marks = tuple(torch.where(live, a, b) for a, b in zip(new, marks, strict=True))
            kp = torch.where(live & moved, j, kp)
        return torch.stack(marks, 1), kp

    @torch.no_grad()
    def start(
        self, fills: np.ndarray, noise: Noise | None, members: np.ndarray | None = None
    ) -> Dream:
        """Dreams primed on the given fillings (positions in the priming set), following the
        ensemble `members` (default: member 0).

        The LSTM has read the filling's first P samples (t = 0 … (P−1)·DT); x̂ is drawn from
        the followed member's prediction for t = P·DT (from the last primed sample, for a
        residual model), where the dream continues.
        """
        fills = np.asarray(fills, dtype=np.int64)
        self._prime(fills)
        index = torch.from_numpy(fills).to(self.device)
        n = len(fills)
        member = torch.zeros(n, dtype=torch.int64, device=self.device)
        if members is not None:
            member = torch.as_tensor(np.asarray(members), dtype=torch.int64).to(self.device)
        pi, mu, ls = self._cache_pi[index], self._cache_mu[index], self._cache_ls[index]
        rows = torch.arange(n, device=self.device)
        mix = Mixture(pi[rows, member], mu[rows, member], ls[rows, member])
        u, eps = (noise.u[0], noise.eps[0]) if noise is not None else (None, None)
        x_next, m_next = self.first(self._cache_x[index], mix, u, eps)
        if self.mean_mass:
            m_next = torch.stack([r.first(self._cache_x[index], Mixture(pi[:, j], mu[:, j],
                                                                        ls[:, j]), u, eps)[1]
                                  for j, r in enumerate(self.members)]).mean(0)  # fmt: skip
        # Fresh dense tensors: the same strides as the model step returns (no recompiles).
        x = x_next.new_empty(n, MASS_INDEX).copy_(x_next)
        m = m_next.new_empty(n).copy_(m_next)
        k = torch.from_numpy(self.priming.lengths[fills]).to(self.device)
        dx, dm = self._disagreement(Mixture(pi, mu, ls), dim=1)
        dream = Dream(x, self._cache_h[index], self._cache_c[index], m, k, member, dx, dm,
                      self._cache_marks[index], self._cache_kp[index])  # fmt: skip
        self.check_finite(dream, fills)
        return dream

    def _disagreement(self, mix: Mixture, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(dx, dm) [N]: std across members (along `dim`) of their mixture means."""
        if self.n_members == 1:
            z = torch.zeros(mix.mu.shape[0] if dim == 1 else mix.mu.shape[1], device=self.device)
            return z, z.clone()
        sd = mixture_mean(mix).std(dim, correction=0)
        return sd[:, :MASS_INDEX].mean(1), sd[:, MASS_INDEX]

    # --- dreaming ------------------------------------------------------------------------

    def noise(self, steps: int, n: int, generator: torch.Generator | None) -> Noise | None:
        """Random numbers for `steps` model steps of n dreams (None at κ = 0: nothing random)."""
        drawn = super().noise(steps, n, generator)
        return None if drawn is None else Noise(*drawn)

    def _ends(self, x, k, alive, done, marks, kp):
        """The cycle's ends of the live dreams after a model step, on x̂ as the cycle reads a
        machine's samples: the exit tilt angle (filled), no progress for STUCK_TIME (stuck),
        the time limit. Returns (done, ended: the dreams that ended at this step, marks, kp);
        which end it was, `_which_end` reads afterwards from their frozen state."""
        lift, tilt, v = self._decode_ends(x)
        old = marks.unbind(1)
        moved, *new = progress_step(*old, lift, tilt, v, DT)
        marks = torch.where(alive[:, None], torch.stack(new, 1), marks)
        kp = torch.where(alive & moved, k, kp)
        stuck, limited = ended_by_count(k, k - kp)
        ended = alive & (reached_exit(tilt) | stuck | limited)
        return done | ended, ended, marks, kp

    def _decode_ends(self, x):
        """θ_lift, θ_tilt [deg] and v [m/s] of x̂, what the cycle's ends read."""
        return (x[:, self._ends_cols] * self._ends_std + self._ends_mean).unbind(1)

    def _which_end(self, x, k, kp, done):
        """(exited, stuck, limited) of the dreams that ended (`done`), in the cycle's order of
        precedence. An ended dream is frozen (x̂, k and the progress step stay as they were),
        so its state now is the one it ended in: one test at the end of an agent step gives
        what testing at every model step gave, with fewer ops per step."""
        stuck, limited = ended_by_count(k, k - kp)
        exited = done & reached_exit(self._decode_ends(x)[1])
        stuck = done & ~exited & stuck
        return exited, stuck, done & ~exited & ~stuck & limited

    def _head_and_sample(self, h, x, m, k, done, marks, kp, u, eps):
        """MDN head on the new h, sampling at κ, freezing of ended dreams, end tests."""
        x_next, m_next, _ = self.predict(h, x, u, eps)
        alive = ~done
        x = torch.where(alive[:, None], x_next, x)
        m = torch.where(alive, m_next, m)
        k = k + alive
        return x, m, k, *self._ends(x, k, alive, done, marks, kp)

    def _model_steps(self, h0, c, x, m, k, marks, kp, a_n, u, eps, steps: int):
        """`steps` model steps of one member's dreams under the normalised commands a_n [N, 3]
        (u, eps [S, N, ...], None at κ = 0). Returns (h, c, x, m, k, marks, kp, done).

        A function of tensors alone, so that `torch.compile` can fuse it whole (`compile`).
        Dreams that end are frozen: their h and c are put back after each later LSTM step.
        Eager, only the ended dreams are indexed, once any has ended (rare); compiled, every
        dream is masked (a graph has no data-dependent branch, and fused masks cost nothing).
        """
        n, hidden = a_n.shape[0], self.hidden_size
        compiled = torch.compiler.is_compiling()
        # The model input [h, x̂, a_n, t/T_s] lives in one buffer: the cell writes h into it.
        inputs = self.buffer(n)
        h = inputs[:, :hidden]
        h.copy_(h0)
        inputs[:, hidden : hidden + MASS_INDEX] = x
        inputs[:, hidden + MASS_INDEX : -1] = a_n
        done = torch.zeros(n, dtype=torch.bool, device=self.device)
        frozen = None
        for s in range(steps):
            u_s, eps_s = (u[s], eps[s]) if u is not None else (None, None)
            inputs[:, -1] = k * self._time_step
            if compiled:
                kept_h, kept_c = h.clone(), c
            elif frozen is not None:
                kept_h, kept_c = h[frozen], c[frozen]
            c = self.lstm_step(inputs, c)
            if compiled:
                h.copy_(torch.where(done[:, None], kept_h, h))
                c = torch.where(done[:, None], kept_c, c)
            elif frozen is not None:
                h[frozen], c[frozen] = kept_h, kept_c
            x, m, k, done, ended, marks, kp = self._head_and_sample(
                h, x, m, k, done, marks, kp, u_s, eps_s
            )
            inputs[:, hidden : hidden + MASS_INDEX] = x
            if not compiled and bool(ended.any()):
                frozen = torch.nonzero(done)[:, 0]
        # contiguous_format: a plain clone keeps the buffer's row stride at N = 1, and the
        # next compiled call would see a new stride (a recompile).
        return h.clone(memory_format=torch.contiguous_format), c, x, m, k, marks, kp, done

    @torch.no_grad()
    def act(
        self, dream: Dream, action: torch.Tensor, noise: Noise | None, steps: int
    ) -> tuple[Dream, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Hold `action` [N, 3] (signal units, already checked) for `steps` model steps.

        Returns the new dreams and, per dream, whether during these steps x̂ reached the exit
        tilt angle (filled: terminated), made no progress for STUCK_TIME (stuck: terminated,
        nothing weighed) or reached the time limit (truncated): the cycle's rules
        (`dreamfill.cycle`) on x̂. Dreams that end are frozen for the rest of the steps.
        """
        if self.n_members > 1:
            return self._act_ensemble(dream, action, noise, steps)
        a_n = (action - self._act_mean) / self._act_std
        u, eps = (noise.u, noise.eps) if noise is not None else (None, None)
        h, c, x, m, k, marks, kp, done = self._steps(
            dream.h, dream.c, dream.x, dream.m, dream.k, dream.marks, dream.k_progress, a_n,
            u, eps, steps,
        )  # fmt: skip
        out = Dream(x, h, c, m, k, dream.member, dream.dx, dream.dm, marks, kp)
        return out, *self._which_end(x, k, kp, done)

    def _act_ensemble(
        self, dream: Dream, action: torch.Tensor, noise: Noise | None, steps: int
    ) -> tuple[Dream, torch.Tensor, torch.Tensor, torch.Tensor]:
        """`act` for K members: each steps its own LSTM on the followed member's x̂."""
        a_n = (action - self._act_mean) / self._act_std
        u, eps = (noise.u, noise.eps) if noise is not None else (None, None)
        h, c, x, m, k, marks, kp, done, dx, dm = self._ensemble_steps(
            dream.h, dream.c, dream.x, dream.m, dream.k, dream.member, dream.marks,
            dream.k_progress, a_n, u, eps, steps,
        )  # fmt: skip
        out = Dream(x, h, c, m, k, dream.member, dx, dm, marks, kp)
        return out, *self._which_end(x, k, kp, done)

    def _ensemble_model_steps(self, h0, c0, x, m, k, member, marks, kp, a_n, u, eps, steps: int):
        """`_model_steps` for K members, a function of tensors alone (`compile` fuses it):
        every member steps its LSTM on the followed member's x̂ and the commands; the dream
        takes the followed member's draw (and m̂, or the members' mean m̂). Returns (h, c, x,
        m, k, marks, kp, done, dx, dm), h and c laid out as `Dream`'s."""
        n, hidden = a_n.shape[0], self.hidden_size
        rows = torch.arange(n, device=self.device)
        bufs, cs = [], []
        for j, r in enumerate(self.members):
            buf = r.buffer(n)
            buf[:, :hidden] = h0[:, j * hidden : (j + 1) * hidden]
            buf[:, hidden : hidden + MASS_INDEX] = x
            buf[:, hidden + MASS_INDEX : -1] = a_n
            bufs.append(buf)
            cs.append(c0[:, j * hidden : (j + 1) * hidden])
        done = torch.zeros(n, dtype=torch.bool, device=self.device)
        dx = torch.zeros(n, device=self.device)
        dm = torch.zeros(n, device=self.device)
        for s in range(steps):
            u_s, eps_s = (u[s], eps[s]) if u is not None else (None, None)
            alive = ~done
            xs, ms, means = [], [], []
            for j, r in enumerate(self.members):
                buf = bufs[j]
                buf[:, -1] = k * self._time_step
                kept_h, kept_c = buf[:, :hidden].clone(), cs[j]
                c_new = r.lstm_step(buf, cs[j])
                buf[:, :hidden] = torch.where(alive[:, None], buf[:, :hidden], kept_h)
                cs[j] = torch.where(alive[:, None], c_new, kept_c)
                x_j, m_j, mix = r.predict(buf[:, :hidden], x, u_s, eps_s)
                xs.append(x_j)
                ms.append(m_j)
                means.append(mixture_mean(mix))
            sd = torch.stack(means).std(0, correction=0)
            dx = torch.where(alive, torch.maximum(dx, sd[:, :MASS_INDEX].mean(1)), dx)
            dm = torch.where(alive, torch.maximum(dm, sd[:, MASS_INDEX]), dm)
            x = torch.where(alive[:, None], torch.stack(xs)[member, rows], x)
            m_new = torch.stack(ms).mean(0) if self.mean_mass else torch.stack(ms)[member, rows]
            m = torch.where(alive, m_new, m)
            k = k + alive
            done, _, marks, kp = self._ends(x, k, alive, done, marks, kp)
            for buf in bufs:
                buf[:, hidden : hidden + MASS_INDEX] = x
        h = torch.cat([buf[:, :hidden] for buf in bufs], 1)
        return h, torch.cat(cs, 1), x, m, k, marks, kp, done, dx, dm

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

    def observation(self, dream: Dream, observe: int | None = None) -> np.ndarray:
        """z = (x̂, h, c) [N, 6 + 2H] float32 for the agent (§4.3.2): the state of the followed
        member, or of member `observe` in every dream. That member has read the same samples
        x̂ and commands as the followed one, as a controller's world model reads a machine's
        sensors beside it (Fig. 6) while another member's dream plays the machine."""
        h, c = dream.h, dream.c
        if self.n_members > 1:
            n, hidden = h.shape[0], self.hidden_size
            rows = torch.arange(n, device=self.device)
            which = dream.member if observe is None else observe
            h = h.view(n, self.n_members, hidden)[rows, which]
            c = c.view(n, self.n_members, hidden)[rows, which]
        return torch.cat([dream.x, h, c], 1).to(torch.float32).cpu().numpy()

    def mass_kg(self, dream: Dream) -> np.ndarray:
        """Predicted final mass m̂ [kg] of each dream."""
        return self.normalizer.decode_mass(dream.m).cpu().numpy().astype(np.float64)
