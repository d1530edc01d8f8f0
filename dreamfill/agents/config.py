"""The agents' configurations: the imitation baseline's (`ILConfig`), its fine-tune on the
target pile (`FinetuneConfig`) and the wm_controller's PPO in the dream (`AgentConfig`, with
its named presets).

Free of torch, SB3 and the field, so that the CLI takes its defaults from here (one definition
of each default) and `dreamfill --help` stays fast; `agents.baseline`, `agents.finetune` and
`agents.wm` train with them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from dreamfill.errors import ConfigError
from dreamfill.signals import W1
from dreamfill.table1 import TABLE1


@dataclass(frozen=True)
class ILConfig:
    """Architecture and training of the imitation baseline."""

    window: int = 16
    """Samples of each input the CNN sees (Fig. 9)."""
    channels: int = 3
    """Output channels of the 1-D convolution (Fig. 9)."""
    kernel: int = 3
    """Convolution kernel width [samples] (not given in the paper)."""
    epochs: int = 40
    """Passes over the training windows."""
    batch_size: int = 256
    """Windows per gradient step."""
    lr: float = 1e-3
    """Adam learning rate."""
    test_fraction: float = 0.05
    """Share of fillings held out for the reported loss (the paper's 95/5)."""
    seed: int = 0
    """Seed of the split, the initial weights and the batch order."""


@dataclass(frozen=True)
class FinetuneConfig:
    """The fine-tune on the target pile."""

    material: str = "gravel-0-64"
    """Material of the target pile (field catalogue)."""
    machine: str = "L576"
    """Machine (field catalogue)."""
    fillings: int = 20
    """Fillings on the field, in total (the paper: 20)."""
    parallel: int = 1
    """Piles filled side by side (fillings / parallel each); 1: one pile, fillings in a row."""
    noise: float = 0.1
    """Standard deviation of the exploration noise on each command (OU, 0.3 s)."""
    beta: float = 1.0
    """AWR temperature on standardised advantages."""
    max_weight: float = 20.0
    """Largest AWR weight."""
    anchor: float = 1.0
    """Weight of the squared distance to the starting (IL) policy's commands on the buffer's
    samples: a trust region, so 20 noisy outcomes cannot drag the policy far."""
    epochs: int = 5
    """Passes over the buffer after each round of fillings."""
    lr: float = 3e-4
    """Adam learning rate."""
    batch_size: int = 256
    """Samples per gradient step."""
    time_cost: float = 0.5
    """Reward lost over the whole 22.5 s limit (dense time term)."""
    stuck_cost: float = 0.5
    """Reward lost when the machine gets stuck."""
    w1: float = W1
    """Reward normaliser [kg] (Eq. 14)."""
    eval_fillings: int = 0
    """Fillings on fresh piles of the material before and after, without noise (0: none; these
    are a test, not part of the fine-tune)."""
    seed: int = 0
    """Seed of the piles, the machine noise and the exploration."""

    def check(self) -> None:
        from dreamfill.field.machines import MACHINES
        from dreamfill.field.materials import MATERIALS

        if self.material not in MATERIALS:
            raise ConfigError(f"--material {self.material!r}: expected one of {list(MATERIALS)}")
        if self.machine not in MACHINES:
            raise ConfigError(f"--machine {self.machine!r}: expected one of {list(MACHINES)}")
        if self.fillings < 1 or self.parallel < 1 or self.fillings % self.parallel:
            raise ConfigError(
                f"--fillings {self.fillings} must be a positive multiple of --parallel "
                f"{self.parallel}"
            )


INIT_COMMANDS = ("imitate", "operator", "zero")
GUARD_NAMES = ("none", "penalty", "terminate")
FOLLOW = ("member", "drawn")
"""Whose dynamics the training and evaluation dreams run (`AgentConfig.follow`)."""


@dataclass(frozen=True)
class AgentConfig:
    """Training of the wm_controller (PPO values come from Table 1)."""

    episodes: int = 30_000
    """Dream episodes to train for (the paper: 30 000)."""
    n_envs: int = 16
    """Dreams stepped together (BatchedDreamEnv)."""
    n_steps: int = 0
    """SB3 n_steps per dream; 0: ceil(Table 1's n_steps / n_envs) (see the module docstring)."""
    eval_every: int = 1000
    """Episodes between evaluations (dream and field)."""
    eval_dreams: int = 32
    """Dreams of each evaluation, one episode each, without exploration noise."""
    field_fillings: int = 8
    """Field fillings of each evaluation (0: no field evaluation)."""
    field_machine: str = "L576"
    """Machine of the field evaluation."""
    kappa: float = TABLE1.tau
    """Dream temperature κ (Table 1's τ)."""
    w1: float = TABLE1.w1
    """Reward normaliser [kg] (Eq. 14)."""
    time_limit: str = "truncate"
    """The dream's 22.5 s rule: `truncate` (SB3 bootstraps) or `fail`."""
    entry_ticks: int = 0
    """Entry program length [samples]; 0: the dream's priming span of the median filling."""
    shared_start: bool = True
    """The dreams prime on exactly the entry program's `ticks` samples of each recorded
    filling (the span the runtime drives on the machine before the policy's first decision);
    False: on the first 10 % of each filling (§4.3.2), whatever the entry program's length."""
    init_command: str = "imitate"
    """The policy's initial actor: `imitate`, regressed on the recorded fillings' commands
    (behaviour cloning on z as the world model reads each filling, see `imitation_set`: PPO
    then starts from what the operators do, inside the data the dream was learnt from, and its
    first episodes reach the exit angle); `operator`, the constant median command after the
    entry span; `zero`, SB3's mean (0, 0, 0), whose dreams never reach the exit angle."""
    imitation_epochs: int = 30
    """Passes over the recorded decisions when `init_command` is `imitate`."""
    imitation_fillings: int = 1000
    """At most this many recorded fillings (drawn with `seed` where there are more) make the
    imitation set: the world model reads each one whole, about 1.2 TFLOP per 1 000 fillings of
    5.5 s at 512 units (16 s on 2 AVX2 cores), and 1 000 give some 30 000 decisions."""
    critic_warmup: int = 200
    """Dream episodes of the initial actor whose discounted returns the critic is fitted to
    before PPO's first update (`warm_critic`), counted among `episodes` and at most a quarter
    of them; 0: SB3's random critic, as in the paper."""
    critic_epochs: int = 30
    """Passes over those episodes' states when fitting the critic."""
    log_std_init: float = -1.0
    """Initial log standard deviation of the policy's Gaussian (SB3's default is 0: std 1,
    a command swinging over its whole range every 225 ms)."""
    guard: str = "none"
    """What the dream does with an ensemble's disagreement u: `none`, `penalty` (MOPO: every
    step's reward − guard_lambda · u) or `terminate` (MOReL: end unrewarded where u >
    guard_threshold); needs a `train-wm --ensemble K` world model."""
    guard_lambda: float = 1.0
    """λ of the `penalty` guard."""
    guard_threshold: float = 0.5
    """Disagreement (normalised units) above which the `terminate` guard halts a dream."""
    reward_mass: str = "followed"
    """Whose final-mass prediction m̂ the dream's reward reads: `followed`, the member the
    dream follows (and the controller runs beside); `mean`, the mean of every member's m̂
    on that same dream (`dream.core`, needs a `train-wm --ensemble K` world model; all K are
    stepped, about K times the dream's cost). The judges of `choose` read the same."""
    select: str = "dream"
    """Which evaluation picks `best/`: `dream` (the highest dream reward, the paper's way),
    `field` (the highest field reward on the training materials, the policy before PPO
    included: where the dream overrates what PPO found, the machine's own test decides;
    never the test pile), `others` (the highest discounted return in the other ensemble
    members' dreams, `MemberDreams`, the policy before PPO included: a held-out dream, as a
    held-out set stops a fit early) or `every` (the highest mean discounted return in every
    member's dream, the followed one included: `judge = every`'s score, applied to the
    evaluations within a run; PPO's evaluations only, so `best/` is always a policy PPO
    trained)."""
    seed: int = 0
    """Seed of PPO, the dreams and the field evaluation."""
    restarts: int = 1
    """Independent PPO runs, seeds `seed` … `seed + restarts − 1` (in `DIR/restarts/seed-S/`);
    the one `choose` rates best is the controller (copied to `DIR`, the choice and every
    run's scores in `DIR/restarts.json`). One PPO seed's outcome varies widely (see
    AGENT_PRESETS["quick"])."""
    choose: str = "own"
    """How the restarts' controller is chosen, in dreams alone, each by the discounted
    return (γ per agent step) of a run's `best/` policy: `own`, in the dream it trained in
    (before this stop: the last evaluation's undiscounted dream reward, which picked a slow
    6.9 t filling over quicker, better ones); `others` (needs a `train-wm --ensemble K`
    world model, K ≥ 2), restart k trains beside member k mod K and is judged in the other
    members' dreams. Each judge drives the policy by the runtime's rules with its own world
    model reading the dreams' samples (`dream.drive.run_in_dream`, the dream test's rules,
    `choose_dreams` dreams primed on the training fillings). A policy's own
    dream rewards the errors it learned to exploit; another member's does not share them.
    `all`: the same restarts, judged in every member's dream, its own included (every
    candidate then has the same judges). `fittest`: every restart trains beside the member
    whose free-running rollouts fit its own held-out fillings best (the lowest `free_rmse` of
    its best/ epoch, `worldmodel.checkpoint.held_out_free_rmse`: no field and no test pile)
    and is judged by its discounted return in that member's dream (on the demo's ensemble
    only the fittest member ranked twelve PPO policies as the field does; on a second
    ensemble it did not, see the README). `validated`: the same, beside the member whose
    dream predicts the final mass of the validation set's fillings best (h = dream MAPE,
    `worldmodel.evaluate.dream_mass_mape`; recordings, not the field): the reward the agent
    maximises is that prediction, and the signals' free-running fit did not tell which
    member's mass head would be exploited. Either way `restarts.json` holds each restart's
    return in every member's dream."""
    judge: str = "member"
    """Whose dreams score the restarts for `choose`: `member`, the rule's own judges (above);
    `every`, every ensemble member's dream, the mean of the returns, whichever member the
    restarts trained beside. A policy that exploits the errors of the member it trained
    beside earns a high return there only: in the other members' dreams it does not (on
    field 2.2, restarts whose own dream promised 10 t scored 0.23-0.24 in another member's
    against 0.53 for the one the field weighed best; the README's "Which dreams judge")."""
    choose_dreams: int = 64
    """Dreams per judging member of the choice among restarts (primed on the training
    fillings)."""
    member: int = 0
    """Ensemble member (of a `train-wm --ensemble K` world model) the controller runs beside
    and is saved with, and the dreams follow (with `follow = member`). Only that member is
    stepped unless a guard, the mean m̂ or drawn dreams need every member."""
    follow: str = "member"
    """Whose dynamics and mass head PPO's dreams (training and evaluation) run: `member`, the
    member above; `drawn`, a member drawn for each dream and episode, every one equally
    likely, while the policy still reads `member`'s state, computed on that dream's samples
    as it is on a machine's (Fig. 6), and the reward is the followed member's m̂. A policy
    then earns only what every member's dream grants (the ensembles of ME-TRPO and MBPO):
    one that exploits one member's errors is paid for it in 1/K of its episodes. Needs a
    `train-wm --ensemble K` world model; all K are stepped (about K times one member's cost,
    `compile` included)."""
    device: str = "cpu"
    """Torch device of the dreams and the policy."""
    precision: str = "float32"
    """The training and evaluation dreams' LSTM matrix multiply: `float32` or `bfloat16`
    (on CPU the 512-unit dream at 16 dreams is bound by reading its weights, which bfloat16
    halves; the judges of `choose` dream in float32)."""
    compile: bool = False
    """torch.compile each agent step of the training dreams whole (`dream.core.Dreamer`; on
    CPU a C++ compiler is needed; the first step compiles, about 45-65 s on a fresh machine
    and a few seconds once inductor's on-disk cache holds it). The
    evaluation dreams stay eager: they run a few per cent of the agent steps, fewer seconds
    than compiling them would take."""

    def steps_per_env(self) -> int:
        return self.n_steps or max(1, math.ceil(TABLE1.n_steps / self.n_envs))

    def dream_guard(self) -> dict:
        """The guard keywords of `BatchedDreamEnv`."""
        return {"guard": None if self.guard == "none" else self.guard,
                "guard_lambda": self.guard_lambda,
                "guard_threshold": self.guard_threshold}  # fmt: skip


AGENT_PRESETS: dict[str, AgentConfig] = {
    # The paper's 30 000 episodes; best/ by the dream's reward.
    "paper": AgentConfig(),
    # The quick pipeline's: the field on
    # the training piles every 1 000 episodes and before PPO (the Fig. 13 gap), best/ by the
    # dream's reward, as in the paper: the controller is trained and chosen in the dream alone.
    # From the operators' median command: on the `dream` world model (field 2.1) the imitated
    # start curled back after 2.7 s and PPO stayed there (field 4.4 t in 2.6 s, the dream
    # within 10 %), from the median command it reached 7.2 t in 5.3 s (dream 7.3 t, 4.9 s).
    # Three restarts: on the pipeline's `dream` model three PPO seeds ended at 5.4, 7.5 and
    # 6.2 t in the field (2.7, 7.5 and 3.5 s; dream 6.6, 7.9 and 6.8 t): the dream's reward
    # ranked them as the field does, so the dream alone picks the run. On field 2.2 the own
    # dream ranked them against the field; the quick pipeline trains and chooses on a
    # 3-member ensemble (`choose`, experiments.presets.QUICK). 10 000 episodes, not 3 000 (1.5
    # min on one core; 10 000 take about 3 min beside a second run): on the
    # demo's ensemble (field 2.2) the field's mass on the training piles still rose after
    # 3 000, from 6.67 t to 7.03 t at 10 000 (mean of ten seeds' evaluations, 6 fillings
    # each); the paper's PPO converged after about 10 000. Four restarts: two at a time on
    # two cores take as long as three.
    # compile: the 16 training dreams' agent steps take about a seventh of the eager time.
    "quick": AgentConfig(episodes=10_000, eval_every=1000, field_fillings=6,
                         init_command="operator", restarts=4, compile=True),  # fmt: skip
}
"""Named agent configurations (the pipeline's presets point here)."""
