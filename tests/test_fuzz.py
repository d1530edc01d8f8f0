"""Property-based fuzzing (issue 13): every input either loads to valid data or is refused with
the project's UserError, never anything else.

Each property runs twice: a bounded profile inside `make test` (FAST) and a long one under the
`slow` marker (`make test-slow`). Inputs start from valid files and are mutated: values
replaced by NaN, inf, huge, negative or wrong-typed ones, rows dropped, duplicated or
shuffled, bytes flipped or cut, keys misspelt or removed.
"""

import io
import json
import math
import tempfile
import warnings
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from test_label import synth_log  # tests/ is on sys.path under pytest
from test_worldmodel_data import synthetic_fills

from dreamfill.dataset import Normalizer, Sequences
from dreamfill.errors import UserError
from dreamfill.field.machines import MACHINES, Machine
from dreamfill.field.materials import MATERIALS, Material
from dreamfill.logs.contract import COLUMN_SIGNAL, fill_runs
from dreamfill.logs.fills import validate_fills
from dreamfill.logs.importers import import_csv, read_mapping
from dreamfill.logs.label import LabelConfig
from dreamfill.logs.log import LOG_SCHEMA, log_metadata, read_log
from dreamfill.signals import DT, accepted_range
from dreamfill.worldmodel.presets import load_preset, preset_toml

FAST = settings(
    max_examples=40,
    deadline=None,
    derandomize=True,  # the same examples every run: `make test` is reproducible
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
SLOW = settings(FAST, max_examples=2000, derandomize=False)

LOG = synth_log(n_cycles=1, retry_every=0)[0].head(300)
FILLS = synthetic_fills(3, seed=7)
IDS = {"machine": "L576", "operator": "op-1", "site": "site-1"}

WEIRD = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -1.0, 1e3, 1e6, -1e6, 1e9, 1e300, 57.3, 100.0]),
    st.integers(-(2**70), 2**70),
    st.text(max_size=8),
    st.booleans(),
    st.none(),
)


def both(*strategies):
    """(fast test, slow test) of one property."""

    def make(body):
        fast = FAST(given(*strategies)(body))
        slow = pytest.mark.slow(SLOW(given(*strategies)(body)))
        return fast, slow

    return make


def _refused_or_valid(load):
    """Run `load`; a UserError is a refusal; anything but success or UserError fails."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return load()
        except UserError:
            return None


def _assert_in_range(df: pl.DataFrame, valid: pl.Series | None = None):
    for c in df.columns:
        if c in COLUMN_SIGNAL:
            low, high = accepted_range(COLUMN_SIGNAL[c])
            col = df[c] if c != "m_scale" or valid is None else df[c].filter(valid)
            assert col.is_finite().all() and (col >= low).all() and (col <= high).all(), c


# --- CSV and Parquet logs --------------------------------------------------------------------

CSV_TEXT = LOG.write_csv().encode()


def _mutate_bytes(data: bytes, edits) -> bytes:
    b = bytearray(data)
    for kind, pos, value in edits:
        if not b:
            break
        i = pos % len(b)
        if kind == "set":
            b[i] = value
        elif kind == "insert":
            b.insert(i, value)
        elif kind == "delete":
            del b[i]
        else:  # cut
            b = b[:i]
    return bytes(b)


EDITS = st.lists(
    st.tuples(
        st.sampled_from(["set", "insert", "delete", "cut"]),
        st.integers(0, 10**6),
        st.integers(0, 255),
    ),
    max_size=6,
)


def _cell_edits(frame: pl.DataFrame):
    return st.lists(
        st.tuples(st.sampled_from(frame.columns), st.integers(0, frame.height - 1), WEIRD),
        max_size=4,
    )


def _set_cells(frame: pl.DataFrame, edits) -> pl.DataFrame:
    cols = {c: frame[c].to_list() for c in frame.columns}
    for c, row, value in edits:
        cols[c][row] = value
    return pl.DataFrame({c: pl.Series(c, v, dtype=pl.Object) for c, v in cols.items()}).select(
        pl.all().map_elements(lambda x: "" if x is None else str(x), return_dtype=pl.String)
    )


def _csv_property(edits, cells, prefix, separator):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rec.csv"
        text = CSV_TEXT
        if cells:
            buf = io.BytesIO()
            _set_cells(LOG, cells).write_csv(buf, separator=separator)
            text = buf.getvalue()
        path.write_bytes(prefix + _mutate_bytes(text, edits))
        out = Path(tmp) / "rec.parquet"
        result = _refused_or_valid(lambda: import_csv(path, out))
        if result is None:
            assert not out.exists()  # a refused import leaves no output
            return
        log = read_log(out).data
        _assert_in_range(log, log["m_scale_valid"])
        assert (log["t"].diff().drop_nulls() > 0).all()


test_csv_fuzz, test_csv_fuzz_slow = both(
    EDITS,
    _cell_edits(LOG),
    st.sampled_from([b"", b"\xef\xbb\xbf", b"\xff\xfe", b"\xe9"]),
    st.sampled_from([",", ";", "\t"]),
)(_csv_property)


@example(edits=[("set", 60021, 128)], cells=[])  # pyarrow: UnicodeDecodeError in the footer
def _parquet_property(edits, cells):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "log.parquet"
        frame = LOG
        if cells:
            frame = LOG.with_columns(pl.col(pl.Float32).cast(pl.Float64))
            for c, row, value in cells:
                if LOG_SCHEMA[c] in (pl.Float32(), pl.Float64()) and isinstance(value, float):
                    values = frame[c].to_numpy().copy()
                    values[row] = value
                    frame = frame.with_columns(pl.Series(c, values))
        table = frame.to_arrow().replace_schema_metadata(log_metadata())
        buf = io.BytesIO()
        pq.write_table(table, buf)
        path.write_bytes(_mutate_bytes(buf.getvalue(), edits))
        log = _refused_or_valid(lambda: read_log(path))
        if log is not None:
            _assert_in_range(log.data, log.data["m_scale_valid"])


test_parquet_log_fuzz, test_parquet_log_fuzz_slow = both(EDITS, _cell_edits(LOG))(_parquet_property)


# --- fills tables ----------------------------------------------------------------------------

ROW_OPS = st.lists(
    st.tuples(
        st.sampled_from(["drop", "duplicate", "swap", "concat", "fill_id", "cast", "t"]),
        st.integers(0, 10**6),
        st.integers(-3, 3),
    ),
    max_size=3,
)


def _row_ops(frame: pl.DataFrame, ops) -> pl.DataFrame:
    for kind, pos, k in ops:
        i = pos % frame.height
        if kind == "drop":
            frame = pl.concat([frame.head(i), frame.slice(i + 1)])
        elif kind == "duplicate":
            frame = pl.concat([frame.head(i + 1), frame.slice(i)])
        elif kind == "swap":
            order = np.arange(frame.height)
            j = (i + k) % frame.height
            order[i], order[j] = order[j], order[i]
            frame = frame[order]
        elif kind == "concat":
            frame = pl.concat([frame, frame.head(i + 1)])
        elif kind == "fill_id" and frame["fill_id"].dtype.is_integer():
            ids = frame["fill_id"].to_numpy().copy()
            ids[i] += k
            frame = frame.with_columns(fill_id=pl.Series(ids))
        elif kind == "cast":
            name = frame.columns[pos % len(frame.columns)]
            frame = frame.with_columns(pl.col(name).cast(pl.String))
        elif kind == "t" and frame["t"].dtype.is_float():
            t = frame["t"].to_numpy().copy()
            t[i] += k * DT / 2
            frame = frame.with_columns(t=pl.Series(t))
        if frame.height == 0:
            break
    return frame


def _fills_property(ops, cells):
    frame = _row_ops(FILLS, ops)
    for c, row, value in cells:
        if frame.height and isinstance(value, float) and frame[c].dtype.is_float():
            values = frame[c].to_numpy().copy()
            with np.errstate(over="ignore"):  # float32 overflow: inf, one more weird value
                values[row % frame.height] = value
            frame = frame.with_columns(pl.Series(c, values))
    fills = _refused_or_valid(lambda: validate_fills(frame, "fuzz.parquet"))
    if fills is None:
        return
    _assert_in_range(fills)
    ids = fills["fill_id"].to_numpy()
    bounds = fill_runs(ids)
    assert len(np.unique(ids)) == len(bounds) - 1  # every filling contiguous, ids unique
    t = fills["t"].to_numpy()
    assert np.all(np.abs(t[bounds[:-1]]) <= DT)
    inner = np.ones(len(t) - 1, dtype=bool)
    inner[bounds[1:-1] - 1] = False
    assert (np.diff(t)[inner] > 0).all()
    seqs = Sequences(fills, Normalizer.fit(fills))
    assert len(seqs) == len(bounds) - 1 and int(seqs.lengths.sum()) == fills.height


test_fills_fuzz, test_fills_fuzz_slow = both(ROW_OPS, _cell_edits(FILLS))(_fills_property)


# --- every TOML schema -----------------------------------------------------------------------


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return (
            "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
        )
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):  # TOML has no null: None is left out
        return "[" + ", ".join(_toml_value(x) for x in v if x is not None) + "]"
    if isinstance(v, dict):
        inner = ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()
                          if x is not None)  # fmt: skip
        return "{ " + inner + " }"
    raise TypeError(v)


def _dumps(doc: dict) -> str:
    """A TOML text of `doc` (top-level scalars, then one [table] per nested dict)."""
    plain = [f"{json.dumps(k)} = {_toml_value(v)}" for k, v in doc.items() if v is not None
             and not isinstance(v, dict)]  # fmt: skip
    tables = [
        f"[{json.dumps(k)}]\n"
        + "\n".join(
            f"{json.dumps(a)} = {_toml_value(b)}" for a, b in v.items() if b is not None
        )  # fmt: skip
        for k, v in doc.items()
        if isinstance(v, dict)
    ]
    return "\n".join(plain) + "\n" + "\n\n".join(tables) + "\n"


TOML_EDITS = st.lists(
    st.tuples(
        st.sampled_from(["set", "delete", "misspell", "add"]),
        st.integers(0, 10**6),
        st.integers(0, 10**6),
        st.one_of(
            WEIRD,
            st.lists(WEIRD, max_size=3),
            st.dictionaries(st.text(max_size=4), WEIRD, max_size=2),
        ),  # fmt: skip
    ),
    max_size=3,
)


def _mutate_doc(doc: dict, edits) -> dict:
    doc = json.loads(json.dumps(doc))  # a deep copy
    for kind, a, b, value in edits:
        tables = [doc, *[v for v in doc.values() if isinstance(v, dict)]]
        tables += [w for v in tables[1:] for w in v.values() if isinstance(w, dict)]
        table = tables[a % len(tables)]
        if not table:
            continue
        key = sorted(table)[b % len(table)]
        if kind == "set":
            table[key] = value
        elif kind == "delete":
            del table[key]
        elif kind == "misspell":
            table[key + "e"] = table.pop(key)
        else:
            table[f"extra{a % 7}"] = value
    return doc


def _mapping_doc() -> dict:
    signals = {c: {"topic": "/t", "field": "data", "scale": 1.0, "offset": 0.0}
               for c in (*COLUMN_SIGNAL.keys() - {"mass"}, "m_scale_valid")}  # fmt: skip
    return {
        "identifiers": dict(IDS),
        "resample": {"max_age": 0.1, "use_header_stamp": False},
        "signals": signals,
    }


def _preset_doc() -> dict:
    import tomllib

    model, train = load_preset("quick")
    return {"base": "quick", **tomllib.loads(preset_toml(model, train))}


def _machine_doc() -> dict:
    import tomllib

    return tomllib.loads(next(iter(MACHINES.values())).to_toml())


def _material_doc() -> dict:
    import tomllib

    return tomllib.loads(next(iter(MATERIALS.values())).to_toml())


SCHEMAS = {
    "labeller": (
        lambda: {
            "approach_time": 3.0,
            "quiet_time": 1.0,
            "max_loading_time": 30.0,
            "min_mass": 1.0,
        },
        LabelConfig.from_toml,
    ),  # fmt: skip
    "mapping": (_mapping_doc, read_mapping),
    "preset": (_preset_doc, load_preset),
    "machine": (_machine_doc, Machine.from_toml),
    "material": (_material_doc, Material.from_toml),
}


@example(schema="preset", edits=[("set", 0, 0, [])], raw_edits=[])  # base = []: TypeError once
def _toml_property(schema, edits, raw_edits):
    make, load = SCHEMAS[schema]
    seed = make()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{schema}.toml"
        path.write_text(_dumps(seed))
        assert _refused_or_valid(lambda: load(path)) is not None  # the seed itself is valid
        text = _dumps(_mutate_doc(seed, edits)).encode()
        path.write_bytes(_mutate_bytes(text, raw_edits))
        _refused_or_valid(lambda: load(path))


test_toml_fuzz, test_toml_fuzz_slow = both(
    st.sampled_from(sorted(SCHEMAS)),
    TOML_EDITS,
    st.lists(EDITS.filter(bool), max_size=1).map(lambda x: x[0] if x else []),  # fmt: skip
)(_toml_property)
