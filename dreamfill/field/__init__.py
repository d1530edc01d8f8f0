"""The field: a physics model of wheel loaders filling their buckets from piles (FIELD.md).

API (for the logs stage and everything after it)::

    from dreamfill.field import MACHINES, MATERIALS, make_piles, simulate_cycles, make_controller

    piles = make_piles(["gravel-0-64"] * 8, seed=1)          # PileBatch, state of 8 piles
    ctrls = [make_controller("op-a", seed=i) for i in range(8)]
    records, piles = simulate_cycles(MACHINES["L576"], piles, ctrls, seed=2)
    # again on the same piles: they lost what entered the buckets and relaxed
    records2, piles = simulate_cycles(MACHINES["L576"], piles, ctrls, seed=3)

`simulate_cycles(machine, piles, controllers, seed, max_time=...)` runs N full cycles (§4.2)
in one batch (machine i on pile i under controller i) and returns `(records, piles_after)`.
`piles` is a `PileBatch` (or a list of materials/names for fresh piles). Each `CycleRecord`
holds `t` [n] (s from the cycle start, every 15 ms), `obs` [n, 6] float32 (OBSERVATIONS order,
signal units, sensor noise included), `act` [n, 3] float32 (ACTIONS order, what the machine
received), `phase` [n] int8 (0 approach, 1 loading, 2 exit), `penetration_index` (first
loading sample), `exit_index` (first exit sample), `mass_true` / `mass_weighed` [kg] (weighed
after the exit, ±1–2 %), `loading_time` [s], `outcome` ("filled", "stuck", "truncated"),
`success`, `material`, `pile_id`, `controller`, `peak_f_lift`, `peak_f_tilt` [kN].

Controllers: `OPERATORS` (name → OperatorParams; six experts over three strategies, `.site`
says where they work), `make_controller(name, seed)` for an expert, "random", "push-no-lift" or
a constant command ("constant:0.22/0.57/0.96", `Constant`), and `Replay(commands)` for
recorded command sequences. They are on the one controller interface (`dreamfill.controller`):
`initial(n)` starts n fillings, `act(carry, obs) -> (carry, action)`. A filling's random
stream is (seed, filling number), so reusing a controller for the next filling gives a
different, reproducible one. `simulate_cycles` drives any controller of that interface; the
scripted operators also get `view`, how full the bucket looks (a human operator's eyes, not a
sensor signal: the weight is never an observation); without it (through the runtime, in
`FieldEnv`) they finish on boom angle or time only.

Seeds: `seed` is an int (machine i uses child i of SeedSequence(seed)) or one seed per machine;
`seed_sequences(s, n)[i]` as a one-element list reproduces machine i of a batch exactly.
Fresh piles from materials use an independent stream of the same seed. Each pile strip holds
roughly 300 t (about 35 fillings); `piles.mass(machine.bucket_width)` tells what is left, and
an approach that finds no face within 15 s ends as "truncated" with no loading samples.

`Field(machine, piles, seed)` is the batched stepping API underneath (state arrays [N],
`step(u_loading)` every 15 ms, phases and weighing included); `FieldEnv` the Gymnasium env of
the loading phase. Materials and machines: `MATERIALS`, `MACHINES`, `Material.from_toml`,
`Machine.from_toml`. `dreamfill field calibrate` checks the field against FIELD.md's targets.
"""

from dreamfill.field.cycle import CycleRecord, simulate_cycles
from dreamfill.field.env import FieldEnv
from dreamfill.field.machines import MACHINES, Machine
from dreamfill.field.materials import MATERIALS, Material
from dreamfill.field.operators import (
    CONSTANT,
    OPERATORS,
    REFERENCE_POLICIES,
    Constant,
    Controller,
    Operator,
    OperatorParams,
    Replay,
    make_controller,
)
from dreamfill.field.pile import PileBatch, concat_piles, make_piles, relax
from dreamfill.field.seeding import seed_sequences
from dreamfill.field.sim import Field

FIELD_VERSION = "2.2"
"""The field's physics version, written beside every result that stands on it (calibration,
optimum, worksites, the pipeline's results). Raise it with every change of what the field
computes: everything learned from an older version is stale. 1: the first field; 2: engine,
converter, the bucket's and the machine's body, honest exit; 2.1: operators' progressive lift,
the face sliding onto the bucket's content, rock rolling back down the face; 2.2: the cycle is
`dreamfill.cycle`'s, stuck judged from the six signals as on a machine (it was the true ground
position and angles)."""

__all__ = [
    "CONSTANT",
    "FIELD_VERSION",
    "MACHINES",
    "MATERIALS",
    "OPERATORS",
    "REFERENCE_POLICIES",
    "Constant",
    "Controller",
    "CycleRecord",
    "Field",
    "FieldEnv",
    "Machine",
    "Material",
    "Operator",
    "OperatorParams",
    "PileBatch",
    "Replay",
    "concat_piles",
    "make_controller",
    "make_piles",
    "relax",
    "seed_sequences",
    "simulate_cycles",
]
