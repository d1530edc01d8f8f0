"""Table 1 lives in `dreamfill.table1` (shared by the dream and the agents); re-exported here."""

from dreamfill.table1 import KAPPA, TABLE1, Table1

__all__ = ["KAPPA", "TABLE1", "Table1"]
