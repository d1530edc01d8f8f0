"""World-model presets by name, and TOML preset files: the one place they are defined.

A TOML preset has a `[model]` table (ModelConfig fields) and a `[train]` table (TrainConfig
fields); `base = "quick"` at the top starts from a named preset and overrides what it lists.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from dreamfill.errors import ConfigError, closest, read_toml
from dreamfill.worldmodel.model import ModelConfig
from dreamfill.worldmodel.train import TrainConfig

MODEL_PRESETS: dict[str, ModelConfig] = {
    # §5.2: one LSTM layer of 512 units, M = 3 — 1 096 237 trainable parameters.
    # Absolute targets, as the paper. `[model] residual = true` (the `dream` preset) predicts
    # increments instead: on the worksite's fillings alone (field v1) it gave better one-step
    # NLL and free-running angles but worse mass MAPE and wheel speed; with dithered exploring
    # operators' data it is what the dream needs (the `dream` preset below).
    "paper": ModelConfig(hidden_size=512, n_mixtures=3),
    # Small enough to train in minutes on 2 CPU cores.
    "quick": ModelConfig(hidden_size=64, n_mixtures=3),
    # The paper's architecture; what differs is in TRAIN_PRESETS["dreamfill"].
    "dreamfill": ModelConfig(hidden_size=512, n_mixtures=3),
    # quick's size, predicting increments; the rest is in TRAIN_PRESETS["dream"]. Tried and not
    # taken: 128 units (three trainings on the quick pipeline's data, field 2.1 and 2.2). They
    # ran free after priming better (h = dream, ÷ std; θ_tilt, θ_lift, f_tilt, f_lift, v,
    # τ_pull, field 2.2: 0.73 / 0.73 / 0.53 / 0.75 / 0.89 / 0.56 against 0.72 / 0.92 / 0.56 /
    # 0.87 / 1.72 / 1.26), with a counterfactual filled/stuck disagreement of 5.1-7.1 %
    # (64: 9.9-16.1 %). But their mass at h = dream was 12.7-16.9 % MAPE, worse than
    # predicting the training mean (10.3 %; 64: 5.5-10.1 %). PPO's outcome depended on the
    # training, as on 64 units: one 128-unit dream transferred (gravel-0-64 7 877 kg in
    # 6.07 s), the next one (the same data in another file order) was exploited (its chosen
    # seed promised 7.8 t, weighed 6.4 t on the training piles, 5 665 kg in 3.55 s on
    # gravel-0-64). 64 units for 100 epochs: h = dream v 5.7.
    "dream": ModelConfig(hidden_size=64, n_mixtures=3, residual=True),
}
TRAIN_PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(batch_size=64, lr=1e-3, max_epochs=100, patience=10),
    # mass_weight 100: with Eq. 10's weight 1 the small model learned no final mass at all
    # (held-out mass NLL 1.17 nats, MAPE equal to predicting the mean); 100 gave 0.90.
    # input_noise stays 0: on the quick data 0.05 lowered the free-running tilt error (h = T,
    # 1.77 → 1.10 of the spread) but doubled the wheel speed's (2.6 → 5.0); 0.15 was worse on
    # all 6 one-step errors and on mass MAPE (3.5 → 8.7 %).
    "quick": TrainConfig(batch_size=16, lr=3e-3, max_epochs=40, patience=6, mass_weight=100.0),
    # The paper's training on all fillings (the §5.1 filter off: our labels are exact, and the
    # stuck and light fillings are the only ones that show what a bad command costs). Measured
    # on the quick data and size only (field v1), against the quick preset: h = dream mass
    # MAPE 11.0 % against 14.5 %, counterfactual mass / reward Spearman 0.07 / 0.31 against
    # −0.06 / 0.26, but h = dream signals worse on 5 of 6 and filled/stuck disagreement 28 %
    # against 24 %: mixed, inside the run-to-run spread. Kept for the reason above, not for a
    # measured win. Tried and not taken: multi_step = 45 (h = dream angles 0.62 / 0.90 against
    # 1.23 / 1.37, mass MAPE 6.3 %, but h = 1 3–4× worse, counterfactual mass Spearman −0.27
    # and disagreement 41 %). No candidate met the counterfactual targets.
    "dreamfill": TrainConfig(batch_size=64, lr=1e-3, max_epochs=100, patience=10, filter=False),
    # The quick model for a dream an agent can trust (issue 10's end-to-end check): quick's
    # size predicting increments (residual), trained on all fillings (filter off: the light
    # and stuck ones are what a bad command costs) of the worksite plus exploring operators
    # with dithered commands (`logs.worksite.explore_sets`, what `pipeline --preset quick`
    # trains it on). Measured on field 2.1, quick data (eval-wm --counterfactual on the
    # validation pile, 200 programs x 4 states), against the absolute quick model on the same
    # data: mass Spearman 0.62 against -0.08, filled/stuck disagreement 10.8 % against 31 %,
    # h = dream mass MAPE 10.1 % against 101 %. Each part is needed: residual on the worksite's
    # fillings alone 0.28 / 7.4 % / 13.8 %, with exploring operators undithered 0.56 / 23.1 % /
    # 17.8 %. (The former `dream` preset, absolute with a dream-mass loss, is superseded.)
    # Tried on it and not taken (field 2.2, the quick pipeline's data, seeds 30-32): the
    # dream-mass loss (dream_mass = 1). Validation h = dream mass MAPE 26.5 / 26.3 / 11.7 %
    # against 19.8 / 16.1 / 16.7 % without; the quick recipe's wm_controller (beside the
    # validated member) 5 419 kg in 3.32 s on gravel-0-64 against 6 487 kg in 19.4 s.
    # Also tried (field 2.2, member 0's data, split and seed; README, "Between piles"): a
    # free-running loss over whole fillings, multi_step = 300. Fed the means back, the dream's
    # own draws threw it off (h = dream f_lift 2.38 of the std, mass MAPE 32.5 %); fed draws
    # (multi_step_kappa = 1.1) its free-running signals were the best yet (0.38-1.09 of the
    # std) but its m̂ became the training mean (counterfactual mass Spearman 0.04 against 0.68).
    # And the dream's mass loss on sampled free runs (dream_mass = 1, dream_mass_kappa = 1.1):
    # mass Spearman 0.34, and PPO in its dream filled 7 297 kg in 6.28 s on gravel-0-64.
    "dream": TrainConfig(batch_size=16, lr=3e-3, max_epochs=40, patience=6, mass_weight=100.0,
                         filter=False),  # fmt: skip
}


def model_config(preset: str) -> ModelConfig:
    """The architecture of a named preset or a TOML preset file."""
    return load_preset(preset)[0]


def load_preset(preset: str | Path) -> tuple[ModelConfig, TrainConfig]:
    """(ModelConfig, TrainConfig) of a preset name ('quick', 'paper') or a TOML file."""
    name = str(preset)
    if name in MODEL_PRESETS:
        return MODEL_PRESETS[name], TRAIN_PRESETS[name]
    path = Path(name)
    if path.suffix != ".toml" and not path.is_file():
        raise ConfigError(
            f"unknown preset {name!r}; expected one of {list(MODEL_PRESETS)} or a .toml file"
        )
    doc = read_toml(path, "preset file")
    unknown = set(doc) - {"base", "model", "train"}
    if unknown:
        raise ConfigError(
            f"{path}: unknown top-level key(s) {sorted(unknown)}; expected 'base', [model], [train]"
        )
    base = doc.get("base", "paper")
    if not isinstance(base, str) or base not in MODEL_PRESETS:
        raise ConfigError(f"{path}: base = {base!r}; expected one of {list(MODEL_PRESETS)}")
    model = _override(MODEL_PRESETS[base], doc.get("model", {}), path, "model")
    train = _override(TRAIN_PRESETS[base], doc.get("train", {}), path, "train")
    return model, train


def _override(config, table, path: Path, section: str):
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: [{section}] must be a table")
    fields = {f.name: f for f in dataclasses.fields(config)}
    for key, value in table.items():
        if key not in fields:
            raise ConfigError(
                f"{path}: [{section}] has unknown field {key!r}{closest(key, fields)}; expected "
                f"one of {list(fields)}"
            )
        expected = type(getattr(config, key))
        ok = isinstance(value, expected) or (expected is float and isinstance(value, int))
        if not ok or isinstance(value, bool) != (expected is bool):
            raise ConfigError(
                f"{path}: [{section}] field {key!r} = {value!r}, expected a {expected.__name__}"
            )
    for key, value in table.items():  # numbers finite and in range (NaN, inf, -5 units)
        low, high = _LIMITS.get(key, (-math.inf, math.inf))
        if isinstance(value, int | float) and not isinstance(value, bool):
            if not (math.isfinite(value) and low <= value <= high):
                raise ConfigError(
                    f"{path}: [{section}] field {key!r} = {value!r}; expected a finite number"
                    + (f" in [{low:g}, {high:g}]" if math.isfinite(low) else "")
                )
    try:
        out = dataclasses.replace(
            config, **{k: type(getattr(config, k))(v) for k, v in table.items()}
        )
    except ConfigError as err:
        raise ConfigError(f"{path}: [{section}] {err}") from err
    if section == "model" and not out.log_sigma_min < out.log_sigma_max:
        raise ConfigError(f"{path}: [model] log_sigma_min must be below log_sigma_max")
    return out


_LIMITS: dict[str, tuple[float, float]] = {
    "hidden_size": (1, 16_384),
    "n_mixtures": (1, 64),
}
"""Bounds of preset fields that their configs do not check themselves."""


def preset_toml(model: ModelConfig, train: TrainConfig) -> str:
    """A TOML preset file that reproduces these configs."""
    lines = []
    for section, config in (("model", model), ("train", train)):
        lines.append(f"[{section}]")
        for k, v in dataclasses.asdict(config).items():
            lines.append(f"{k} = {_toml_value(v)}")
        lines.append("")
    return "\n".join(lines)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    return repr(v)
