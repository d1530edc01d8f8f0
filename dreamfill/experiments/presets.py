"""The pipeline presets: one frozen dataclass per preset, naming every stage's settings.

`quick` is what `make demo` runs (≤ 30 min on 2 CPU cores, measured in the README); `paper` is
the paper's scale (§5.1: ~20 000 fillings, the 512-unit world model, 30 000 PPO episodes);
`tiny` is the test-only run (a handful of fillings, one epoch, a few hundred PPO steps).

Where the recipe is set: `QUICK.explore` (the exploring operators' fills sets the world model
also learns from), `QUICK.world_model` (a world-model preset name of
`dreamfill.worldmodel.presets` or a TOML preset file) and `QUICK.agent` (the `AgentConfig` of
PPO in the dream). Change those fields to change what `dreamfill pipeline --preset quick` and
`make demo` train.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from dreamfill.agents.config import AGENT_PRESETS, AgentConfig, FinetuneConfig, ILConfig
from dreamfill.errors import ConfigError
from dreamfill.logs.worksite import PRESETS as WORKSITE_PRESETS
from dreamfill.logs.worksite import FillsConfig, WorksiteConfig, explore_sets
from dreamfill.worldmodel.evaluate import TARGET_MAPE_PAPER

TEST_MATERIAL = "gravel-0-64"
"""The paper's test pile (§5.4): the field test, the fine-tune and Fig. 14–15 use it."""


@dataclass(frozen=True)
class PipelinePreset:
    """Every setting of one `dreamfill pipeline` run."""

    name: str
    """Preset name (written into results.json)."""
    worksite: tuple[WorksiteConfig, ...]
    """Recording sessions (`dreamfill simulate worksite`), one after another."""
    explore: tuple[FillsConfig, ...] = ()
    """Exploring operators' fills sets (`logs.worksite.explore_sets`) the world model learns
    from beside the worksite's fillings, as `train-wm --data` repeated; the dream still primes
    on the worksite's fillings only."""
    world_model: str = "quick"
    """World-model preset (`quick`, `paper`, `dreamfill`, `dream`) or a TOML preset file."""
    world_model_epochs: int | None = None
    """Override of the preset's max_epochs (None: the preset's)."""
    world_model_members: int = 1
    """World models trained (`train-wm --ensemble K`: seeds seed … seed + K − 1, one split);
    with K ≥ 2, `DIR/models/world_model/` is the ensemble directory, from which `agent.choose`
    picks the dreams PPO trains and is judged in."""
    world_model_more: int = 0
    """Members added (the next seeds) when none of the first `world_model_members` predicts
    the validation set's final masses within the paper's 10.5 % (h = dream MAPE, the figure
    `agent.choose = "validated"` picks the member by): which member's dream PPO trains in
    decides what it learns, and a poor member's dream is exploited. 0: never."""
    world_model_more_above: float = TARGET_MAPE_PAPER
    """The validation h = dream MAPE [%] above which `world_model_more` members are added (the
    paper's, §6.1)."""
    agent: AgentConfig = field(default_factory=AgentConfig)
    """PPO in the dream (train-agent)."""
    validation: FillsConfig = FillsConfig(machine="validation", operator="op-v",
                                          material=TEST_MATERIAL, n=200)  # fmt: skip
    """The validation set (§5.1: an unseen operator and machine on the test material)."""
    imitation: FillsConfig = FillsConfig(machine="L576", operator="op-a",
                                         material="blasted-rock-0-200", n=100,
                                         site="imitation")  # fmt: skip
    """The imitation set (§5.3: ~100 fillings of one expert on one pile)."""
    il: ILConfig = ILConfig()
    """The baseline's training (train-il)."""
    finetune: FinetuneConfig = FinetuneConfig(material=TEST_MATERIAL, machine="L576",
                                              fillings=20)  # fmt: skip
    """baseline_rl: the fine-tune on the test pile (finetune-il)."""
    materials: tuple[str, ...] = (TEST_MATERIAL, "gravel-16-32", "blasted-rock-0-200")
    """Field-test materials (the first is the test pile of the headline figures)."""
    machine: str = "L576"
    """Field-test machine."""
    operator: str = "op-a"
    """The expert called `operator` in the field test (the imitation set's expert)."""
    trials: int = 10
    """Field-test fillings per controller and material (the paper: 10)."""
    dreams: int = 32
    """Dream-test dreams per controller and material."""
    seed: int = 0
    """Seed of the field and dream tests."""

    def check(self) -> None:
        if not self.materials:
            raise ConfigError(f"preset {self.name}: expected at least one field-test material")
        if self.trials < 1 or self.dreams < 1:
            raise ConfigError(f"preset {self.name}: trials and dreams must be positive")
        if self.world_model_members < 1:
            raise ConfigError(f"preset {self.name}: world_model_members must be >= 1")
        if self.world_model_more < 0 or (self.world_model_more and self.world_model_members < 2):
            raise ConfigError(f"preset {self.name}: world_model_more must be >= 0, and adds "
                              "members to an ensemble (world_model_members >= 2)")
        if not 0 <= self.world_model_more_above < float("inf"):
            raise ConfigError(f"preset {self.name}: world_model_more_above must be a MAPE in "
                              f"percent, >= 0 and finite, got {self.world_model_more_above!r}")
        if self.agent.choose in ("others", "all") and self.world_model_members < 2:
            raise ConfigError(
                f"preset {self.name}: agent.choose {self.agent.choose!r} needs "
                "world_model_members >= 2"
            )
        if self.agent.judge == "every" and self.world_model_members < 2:
            raise ConfigError(f"preset {self.name}: agent.judge 'every' needs "
                              "world_model_members >= 2")
        materials = [c.material for c in self.explore]
        if len(set(materials)) != len(materials):
            raise ConfigError(
                f"preset {self.name}: explore has two sets of one material ({materials}); "
                "each is written to data/explore-<material>.parquet"
            )


TINY = PipelinePreset(
    name="tiny",
    worksite=(WorksiteConfig(site="1", machine="L576", hours=0.15, seed=1,
                             visit_fillings=(3, 4)),),  # fmt: skip
    explore=(FillsConfig(machine="L576", operator="op-b", material="gravel-16-32", n=2, faces=2,
                         site="explore", explore=1.0, dither=0.3),),  # fmt: skip
    world_model="dream",
    world_model_epochs=1,
    world_model_members=2,
    world_model_more=1,
    agent=AgentConfig(episodes=16, n_envs=4, n_steps=32, eval_every=16, eval_dreams=4,
                      field_fillings=1, restarts=2, choose="validated", judge="every",
                      follow="drawn", choose_dreams=4),  # fmt: skip
    validation=FillsConfig(machine="validation", operator="op-v", material=TEST_MATERIAL, n=4,
                           faces=2),  # fmt: skip
    imitation=FillsConfig(machine="L576", operator="op-a", material="blasted-rock-0-200", n=4,
                          faces=2, site="imitation"),  # fmt: skip
    il=ILConfig(epochs=2),
    finetune=FinetuneConfig(material=TEST_MATERIAL, machine="L576", fillings=2, parallel=2,
                            epochs=1),  # fmt: skip
    materials=(TEST_MATERIAL,),
    trials=2,
    dreams=4,
)
"""Test-only: every stage for real, at a size that runs in seconds."""

QUICK = PipelinePreset(
    name="quick",
    worksite=WORKSITE_PRESETS["quick"],
    # The recipe: the world model's data and preset, and PPO's settings.
    explore=explore_sets(),
    world_model="dream",
    # Three, and two more where none of the three is within the paper's 10.5 % on the
    # validation set: on two draws whose three erred most the validated member went from 10.9
    # to 7.4 % and from 16.1 to 14.5 %, and their controllers met 5 and 3 of issue 12's 6
    # targets where they had met 4 and 2; the demo's three (7.6 % at best) need none, and five
    # cost it 244 s (README, "Five members").
    world_model_members=3,
    world_model_more=2,
    # Every restart's dreams follow a member drawn per episode, the policy reading the
    # validated member's state (`follow = "drawn"`): on two draws on the AVX2 host the kept
    # controller went from 3 to 3 and from 1 to 3 of issue 12's 6 targets, its return on the
    # test pile from 0.573 to 0.586 and from 0.161 to 0.513, and all 8 restarts filled 10/10
    # where 3 of draw 2's 4 had not; it costs the PPO stage about 300 s (README, "PPO in
    # every member's dream").
    agent=replace(AGENT_PRESETS["quick"], choose="validated", judge="every", follow="drawn"),
)
"""`make demo`: ~1 000 recorded fillings and 600 of exploring operators with dithered
commands, the 64-unit residual world model (`dream`) as a 3-member ensemble (5 where none of
the three is within 10.5 % on the validation set), PPO (Table 1) for
10 000 dream episodes from the operators' median command, four seeds, two at a time, all
beside the member whose dream predicts the validation set's final masses best
(`AgentConfig.choose = "validated"`) in every member's dream (`follow = "drawn"`), and the one
every member's dream rates best on average (`judge = "every"`), 10 trials on three materials.
Every member judging, not the validated one alone, and why 600 exploring fillings and not
1 200: README, "Which dreams judge"."""

PAPER = PipelinePreset(
    name="paper",
    worksite=WORKSITE_PRESETS["paper"],
    world_model="paper",
    agent=AGENT_PRESETS["paper"],
)
"""The paper's scale: ~20 000 fillings, 512 LSTM units, 30 000 PPO episodes (Table 1)."""

PIPELINE_PRESETS: dict[str, PipelinePreset] = {p.name: p for p in (TINY, QUICK, PAPER)}


def pipeline_preset(name: str) -> PipelinePreset:
    """A preset by name; a ConfigError lists the names."""
    if name not in PIPELINE_PRESETS:
        raise ConfigError(f"--preset {name!r}: expected one of {list(PIPELINE_PRESETS)}")
    return PIPELINE_PRESETS[name]
