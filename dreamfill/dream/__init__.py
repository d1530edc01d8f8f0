"""The dream environment (§4.3.2): the world model as a Gymnasium env and a batched SB3 VecEnv."""

from dreamfill.dream.core import Dream, Dreamer, DreamError, load_world
from dreamfill.dream.env import DreamEnv, Guard
from dreamfill.dream.priming import PrimingSet, build_priming_set
from dreamfill.dream.table1 import KAPPA, TABLE1, Table1
from dreamfill.dream.vec_env import BatchedDreamEnv
from dreamfill.worldmodel.model import sample_mixture

__all__ = [
    "KAPPA",
    "TABLE1",
    "BatchedDreamEnv",
    "Dream",
    "DreamEnv",
    "DreamError",
    "Dreamer",
    "Guard",
    "PrimingSet",
    "Table1",
    "build_priming_set",
    "load_world",
    "sample_mixture",
]
