"""Recorded logs, their validation and import, and automatic labelling of bucket fillings.

    from dreamfill.logs import read_log, iter_log, write_log, label_logs, read_fills

- `log`: the log format (Parquet, units and sample time in the metadata, an hour per row
  group), `read_log` / `iter_log` validation, `LogWriter` (atomic, never overwrites).
- `importers`: `import_csv`, `import_rosbag` (ROS 2 bags via `rosbags`, mapping TOML).
- `label`: `label_log` / `label_logs` — fillings from penetration to the exit tilt angle, with
  the weighing system's next reading; `score_labels` against ground truth.
- `fills`: the fills table every later stage reads.
- `worksite`: simulated worksite sessions on the field and fills sets (validation, imitation);
  imported lazily since it needs the field.
- `summary`: `dreamfill data summary`.
"""

from dreamfill.logs.fills import FILLS_SCHEMA, read_fills, validate_fills, write_fills
from dreamfill.logs.importers import import_csv, import_rosbag, read_mapping
from dreamfill.logs.label import LabelConfig, label_log, label_logs, score_labels
from dreamfill.logs.log import LOG_SCHEMA, LogGapWarning, LogWriter, iter_log, read_log, write_log

__all__ = [
    "FILLS_SCHEMA",
    "LOG_SCHEMA",
    "LabelConfig",
    "LogGapWarning",
    "LogWriter",
    "import_csv",
    "import_rosbag",
    "iter_log",
    "label_log",
    "label_logs",
    "read_fills",
    "read_log",
    "read_mapping",
    "score_labels",
    "validate_fills",
    "write_fills",
    "write_log",
]
