"""CLI commands of the logs stage: import, label, summarise; simulated worksites."""

from __future__ import annotations

import json
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import polars as pl
import typer

from dreamfill.errors import UserError, check_out_dir, check_out_file
from dreamfill.savedmodel import write_text_atomic


@contextmanager
def _warnings_as_lines():
    """Show library warnings (gaps in a log) as plain `warning:` lines, not tracebacks."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            yield
        finally:
            for w in caught:
                if issubclass(w.category, UserWarning):
                    typer.echo(f"warning: {w.message}", err=True)


@contextmanager
def _no_empty_dirs_on_failure(*paths: Path):
    """Directories that the command creates for `paths` are removed again, if still empty,
    when it fails: a failed command leaves no empty output folders."""
    new: list[Path] = []
    for p in paths:
        p = Path(p).absolute()
        while not p.exists() and p not in new:
            new.append(p)
            p = p.parent
    try:
        yield
    except BaseException:
        for d in sorted(new, key=lambda d: len(d.parts), reverse=True):
            if d.is_dir() and not any(d.iterdir()):
                d.rmdir()
        raise


def _target(out_dir: Path, source: Path) -> Path:
    check_out_dir(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return out_dir / f"{source.stem if source.is_file() else source.name}.parquet"


def register(app: typer.Typer) -> None:
    """Add this stage's commands to the `dreamfill` app."""

    @app.command("import-csv")
    def import_csv_cmd(
        csv: Annotated[
            Path, typer.Argument(help="CSV with a header: t [s], signals, m_scale, ...")
        ],
        out: Annotated[Path, typer.Option("--out", help="directory for the log (<name>.parquet)")],
        machine: Annotated[
            str | None, typer.Option(help="machine id, if the CSV has no `machine` column")
        ] = None,
        operator: Annotated[str | None, typer.Option(help="operator id, if not a column")] = None,
        site: Annotated[str | None, typer.Option(help="site id, if not a column")] = None,
    ) -> None:
        """Convert a CSV recording at 15 ms into a validated log."""
        from dreamfill.logs.importers import import_csv

        ids = {"machine": machine, "operator": operator, "site": site}
        with _no_empty_dirs_on_failure(out), _warnings_as_lines():
            path, checker = import_csv(csv, _target(out, csv), ids)
        r = checker.report
        typer.echo(f"wrote {path}: {r.rows} samples, {r.gaps} gap(s), {r.dropouts} drop-out(s)")

    @app.command("import-rosbag")
    def import_rosbag_cmd(
        bag: Annotated[Path, typer.Argument(help="ROS 2 bag directory (SQLite3 or MCAP storage)")],
        mapping: Annotated[
            Path, typer.Option("--map", help="TOML: topic and field of each signal")
        ],
        out: Annotated[Path, typer.Option("--out", help="directory for the log (<bag>.parquet)")],
    ) -> None:
        """Read a ROS 2 bag, map topics to signals, resample to 15 ms, write a log.

        The mapping form: dreamfill/logs/rosbag_mapping.example.toml in the package.
        """
        from dreamfill.logs.importers import import_rosbag, read_mapping

        spec = read_mapping(mapping)
        with _no_empty_dirs_on_failure(out), _warnings_as_lines():
            path, checker = import_rosbag(bag, spec, _target(out, bag), mapping)
        r = checker.report
        typer.echo(f"wrote {path}: {r.rows} samples, {r.gaps} gap(s), {r.dropouts} drop-out(s)")

    @app.command("label")
    def label_cmd(
        logs: Annotated[list[Path], typer.Argument(help="log files or directories of *.parquet")],
        out: Annotated[Path, typer.Option("--out", help="fills Parquet file to write")],
        piles: Annotated[
            list[Path] | None,
            typer.Option(
                help="pile records (site, machine, t_start, t_end, pile, material; Parquet or "
                "CSV) or a directory of piles-*.parquet, repeatable; without them pile and "
                "material are 'unknown'"
            ),
        ] = None,
        events: Annotated[
            Path | None, typer.Option(help="also write one row per filling here")
        ] = None,
        config: Annotated[
            Path | None, typer.Option(help="labeller thresholds (TOML, fields of LabelConfig)")
        ] = None,
    ) -> None:
        """Find every bucket filling in long logs, attach its weight, write a fills table."""
        from dreamfill.logs.label import LabelConfig, config_dict, label_logs, read_pile_records
        from dreamfill.logs.log import log_files

        config = LabelConfig.from_toml(config) if config else LabelConfig()
        files = [f for p in piles or [] for f in (sorted(p.glob("piles-*")) if p.is_dir() else [p])]
        if piles and not files:
            raise UserError(f"{piles}: no pile records (piles-*.parquet / .csv) found")
        records = pl.concat([read_pile_records(f) for f in files]) if files else None
        check_out_file(out)
        paths = log_files(logs)
        sidecar = out.with_suffix(".label.json")
        if events is not None:
            check_out_file(events, "--events")
            for other, what in ((out, "--out"), (sidecar, "the run's sidecar")):
                if events.absolute() == other.absolute():
                    raise UserError(
                        f"--events {events}: the same file as {what}; pick another name"
                    )
        for target in (out, sidecar):
            if target.exists():
                raise UserError(f"{target}: exists already; not overwriting (remove it first)")
        dirs = (out.parent, *([events.parent] if events is not None else []))
        with _no_empty_dirs_on_failure(*dirs), _warnings_as_lines():
            stats = label_logs(paths, out, config, records, events)
        info = {
            "config": config_dict(config),
            "logs": stats.per_log,
            "rows": stats.rows,
            "fillings": stats.fillings,
            "no_weighing": stats.no_weighing,
            "too_long": stats.too_long,
            "empty": stats.empty,
            "gaps": stats.gaps,
        }
        write_text_atomic(sidecar, json.dumps(info, indent=2))
        typer.echo(
            f"wrote {out}: {stats.fillings} fillings from {len(paths)} log(s), "
            f"{stats.rows} samples; dropped {stats.no_weighing} without a weighing, "
            f"{stats.empty} empty, "
            f"{stats.too_long} too long; {stats.gaps} gap(s)"
        )

    data = typer.Typer(help="Inspect data sets.", no_args_is_help=True)
    app.add_typer(data, name="data")

    @data.command("summary")
    def summary_cmd(fills: Annotated[Path, typer.Argument(help="fills Parquet file")]) -> None:
        """Fillings per site/machine/operator/material; duration and mass distributions."""
        from dreamfill.logs.summary import per_fill, summary_text

        typer.echo(summary_text(per_fill(fills), str(fills)))

    simulate = typer.Typer(help="Record simulated data on the field.", no_args_is_help=True)
    app.add_typer(simulate, name="simulate")

    @simulate.command("worksite")
    def worksite_cmd(
        out: Annotated[
            Path, typer.Option("--out", help="directory: logs/, truth/, piles-*.parquet")
        ],
        site: Annotated[
            str, typer.Option(help="worksite: 1 (sand, gravels, rock) or 2 (rock)")
        ] = "1",
        machine: Annotated[str, typer.Option(help="L576 or L586")] = "L576",
        hours: Annotated[float, typer.Option(help="hours of machine running time")] = 1.0,
        seed: Annotated[int, typer.Option(help="seed of everything random")] = 0,
        preset: Annotated[
            str | None,
            typer.Option(help="quick (~1 000 fillings) or paper (~20 000): all sessions"),
        ] = None,
    ) -> None:
        """Record long working sessions of a machine at a site, as logs at 15 ms."""
        import time

        from dreamfill.logs.worksite import PRESETS, WorksiteConfig, simulate_worksite

        if preset is not None:
            if preset not in PRESETS:
                raise UserError(f"--preset {preset!r}: expected one of {list(PRESETS)}")
            configs = PRESETS[preset]
        else:
            configs = (WorksiteConfig(site=site, machine=machine, hours=hours, seed=seed),)
        check_out_dir(out)
        start = time.perf_counter()
        total = 0
        for config in configs:
            info = simulate_worksite(config, out)
            total += info["fillings"]
            typer.echo(
                f"site-{config.site} {config.machine}: {info['fillings']} fillings "
                f"{info['outcomes']}, {info['samples']} samples, {info['gaps']} logger gap(s), "
                f"logs {', '.join(info['logs'])}"
            )
        typer.echo(f"{total} fillings in {time.perf_counter() - start:.0f} s -> {out}")
        typer.echo(
            f"label them with: dreamfill label {out / 'logs'} --piles {out} --out fills.parquet"
        )

    @simulate.command("fills")
    def fills_cmd(
        out: Annotated[Path, typer.Option("--out", help="fills Parquet file to write")],
        machine: Annotated[str, typer.Option(help="machine of the field catalogue")] = "validation",
        operator: Annotated[
            str,
            typer.Option(help="expert operator of the field catalogue (op-v: not at any worksite)"),
        ] = "op-v",
        material: Annotated[str, typer.Option(help="pile material")] = "gravel-0-64",
        n: Annotated[int, typer.Option("--n", help="number of fillings")] = 200,
        seed: Annotated[int, typer.Option(help="seed")] = 0,
        site: Annotated[str, typer.Option(help="site identifier in the table")] = "field-test",
        explore: Annotated[
            float, typer.Option(help="share of fillings with operator parameters drawn anew")
        ] = 0.0,
        dither: Annotated[
            float,
            typer.Option(help="probability per 225 ms and command of a random command instead"),
        ] = 0.0,
        program: Annotated[
            float,
            typer.Option(help="share of fillings the operator hands to a random command program "
                         "after 0.2-3 s of loading"),
        ] = 0.0,
    ) -> None:
        """Fillings of one operator on one pile type, cut at the cycles' own phase boundaries
        (validation set §5.1, imitation set §5.3)."""
        from dreamfill.logs.worksite import FillsConfig, simulate_fills

        config = FillsConfig(machine=machine, operator=operator, material=material, n=n,
                             seed=seed, site=site, explore=explore, dither=dither,
                             program=program)  # fmt: skip
        check_out_file(out)
        with _no_empty_dirs_on_failure(out.parent):
            fills = simulate_fills(config, out)
        per = fills.group_by("fill_id").agg(pl.col("mass").first(), pl.col("duration").first())
        typer.echo(
            f"wrote {out}: {per.height} fillings, median {per['duration'].median():.2f} s, "
            f"{per['mass'].median():.0f} kg"
        )
