"""A batch of piles: height profiles h(x) over the strip the bucket digs, and their materials.

Each pile is one draw from its material's ranges. The profile is a face at (nearly) the angle of
repose from a toe, a crest, a plateau and a back slope, with smooth bumps. Digging removes
exactly what enters the bucket; between fillings `relax` lets the dug face slide back to the
angle of repose, conserving mass, so consecutive fillings on one pile differ.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from dreamfill.field.materials import MATERIALS, Material
from dreamfill.field.seeding import SeedLike, seed_sequences

DX = 0.05
"""Profile cell width [m]."""
N_CELLS = 720
"""Cells per profile (36 m of strip)."""
TOE_MIN = 7.0
"""Lowest toe position of a fresh pile [m]; the machine starts in front of it."""
SURFACE_MIN = 0.05
"""A cell higher than this [m] belongs to the pile (defines the toe)."""


@dataclass(frozen=True)
class PileBatch:
    """N piles: per-pile material properties (SI units, arrays [N]) and profiles h [N, cells]."""

    material: tuple[str, ...]
    """Material name of each pile."""
    pile_id: tuple[str, ...]
    """Identifier of each pile (unique within a batch made by `make_piles`)."""
    density: np.ndarray
    """ρ [kg/m³]."""
    phi: np.ndarray
    """Internal friction angle [rad]."""
    delta: np.ndarray
    """Soil-tool friction angle [rad]."""
    cohesion: np.ndarray
    """c [Pa]."""
    repose: np.ndarray
    """Angle of repose [rad]."""
    fill_factor: np.ndarray
    """Bucket fill factor."""
    mu_ground: np.ndarray
    """Tyre-ground friction μ."""
    rolling_resistance: np.ndarray
    """Rolling resistance coefficient."""
    granularity: np.ndarray
    """Relative force-noise level."""
    rock_rate: np.ndarray
    """Rock contacts per metre of edge travel in the pile [1/m]."""
    rock_force: np.ndarray
    """Mean rock-contact force [N]."""
    h: np.ndarray
    """Surface height of each cell [m], shape [N, N_CELLS]; cell i spans [i·DX, (i+1)·DX)."""

    def __len__(self) -> int:
        return len(self.material)

    def mass(self, width: float) -> np.ndarray:
        """Mass [kg] in each pile's strip of the given width (the bucket width)."""
        return self.density * width * DX * self.h.sum(axis=1)

    def toe(self) -> np.ndarray:
        """Position [m] of the first cell of each pile higher than SURFACE_MIN."""
        return np.argmax(self.h > SURFACE_MIN, axis=1) * DX

    def select(self, index: Sequence[int] | np.ndarray) -> PileBatch:
        """The piles at `index` (copies), e.g. to repeat one pile for several machines."""
        index = np.asarray(index)
        return PileBatch(
            material=tuple(self.material[i] for i in index),
            pile_id=tuple(self.pile_id[i] for i in index),
            **{k: getattr(self, k)[index].copy() for k in _ARRAYS},
        )

    def with_profiles(self, h: np.ndarray) -> PileBatch:
        """The same piles with new profiles."""
        return replace(self, h=h)


_ARRAYS = (
    "density", "phi", "delta", "cohesion", "repose", "fill_factor", "mu_ground",
    "rolling_resistance", "granularity", "rock_rate", "rock_force", "h",
)  # fmt: skip


def concat_piles(batches: Sequence[PileBatch]) -> PileBatch:
    """One batch of all piles of `batches`, in order."""
    return PileBatch(
        material=sum((b.material for b in batches), ()),
        pile_id=sum((b.pile_id for b in batches), ()),
        **{k: np.concatenate([getattr(b, k) for b in batches]) for k in _ARRAYS},
    )


def make_piles(
    materials: Sequence[Material | str], seed: SeedLike, names: Sequence[str] | None = None
) -> PileBatch:
    """Draw one pile per material. `seed`: an int (pile i uses child i) or one seed per pile."""
    mats = [MATERIALS[m] if isinstance(m, str) else m for m in materials]
    seqs = seed_sequences(seed, len(mats))
    rows = [_draw(m, np.random.default_rng(s)) for m, s in zip(mats, seqs, strict=True)]
    if names is None:
        names = [f"{m.name}-{i}" for i, m in enumerate(mats)]
    h = np.stack([r.pop("h") for r in rows])
    batch = PileBatch(
        material=tuple(m.name for m in mats),
        pile_id=tuple(names),
        h=h,
        **{k: np.array([r[k] for r in rows]) for k in rows[0]},
    )
    return batch.with_profiles(relax(h, batch.repose))


def _draw(m: Material, rng: np.random.Generator) -> dict[str, object]:
    def u(r: tuple[float, float]) -> float:
        return float(rng.uniform(r[0], r[1]))

    out: dict[str, object] = {
        "density": u(m.density),
        "phi": np.radians(u(m.phi)),
        "delta": np.radians(u(m.delta)),
        "cohesion": 1e3 * u(m.cohesion),
        "repose": np.radians(u(m.repose)),
        "fill_factor": u(m.fill_factor),
        "mu_ground": u(m.mu_ground),
        "rolling_resistance": u(m.rolling_resistance),
        "granularity": u(m.granularity),
        "rock_rate": u(m.rock_rate),
        "rock_force": 1e3 * u(m.rock_force),
    }
    x = (np.arange(N_CELLS) + 0.5) * DX
    height = u(m.pile_height)
    toe = TOE_MIN + rng.uniform(0.0, 1.0)
    slope = np.tan(out["repose"] - np.radians(rng.uniform(1.0, 3.0)))  # a face just below repose
    crest = toe + height / slope
    back = crest + rng.uniform(12.0, 18.0)
    h = np.clip(np.minimum((x - toe) * slope, (back - x) * slope + height), 0.0, height)
    # Smooth bumps: white noise through a Gaussian kernel (σ = 0.3 m), scaled to the range.
    kernel = np.exp(-0.5 * (np.arange(-24, 25) * DX / 0.3) ** 2)
    bumps = np.convolve(rng.standard_normal(N_CELLS), kernel / np.sqrt((kernel**2).sum()), "same")
    h = np.maximum(h + u(m.irregularity) * bumps * (h > 0.3), 0.0)
    out["h"] = h
    return out


def relax(h: np.ndarray, repose: np.ndarray, tol: float = 1e-4, max_iter: int = 5000) -> np.ndarray:
    """Let every slope steeper than the angle of repose slide until none is (mass conserved).

    A sandpile relaxation: between neighbouring cells whose height difference exceeds
    DX·tan(repose), a quarter of the excess moves downhill per sweep (a quarter, so that a cell
    that gives to both neighbours never overshoots).
    """
    h = np.array(h, dtype=np.float64)
    limit = (DX * np.tan(repose))[:, None]
    active = np.arange(len(h))
    for _ in range(max_iter):
        diff = h[active, 1:] - h[active, :-1]
        excess = np.abs(diff) - limit[active]
        going = excess.max(axis=1) > tol  # each pile stops on its own (batch = singles)
        if not going.any():
            break
        active, diff, excess = active[going], diff[going], excess[going]
        flow = 0.25 * np.sign(diff) * np.maximum(excess, 0.0)
        h[active, :-1] += flow
        h[active, 1:] -= flow
    return h
