"""``platform study ...`` and ``platform db ...``: each command parses, calls the study layer, prints."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Literal, Optional

import typer

from wqe.cli.common import (ALLOW_MODULES_HELP, CKPT_DIR_HELP, CKPT_EVERY_HELP, DB_HELP, ENV_MODULE_HELP, PACK_HELP,
                            allow_worker_modules, checkpoint_options, fail, find_study, open_store, worker_count)
from wqe.cli.render import live_table, print_status, status_dict

study_app = typer.Typer(no_args_is_help=True, help="Create, run, inspect and export hyperparameter studies.")
db_app = typer.Typer(no_args_is_help=True, help="Database schema management and checkpoint clean-up.")


@db_app.command("upgrade")
def db_upgrade(db: Optional[str] = typer.Option(None, "--db", help=DB_HELP)) -> None:
    """Create or migrate the database schema to this version (the one schema owner)."""
    from wqe.store.engine import current_revision

    engine, _ = open_store(db, migrate=True)
    typer.echo(f"schema at revision {current_revision(engine)}")


@db_app.command("gc")
def db_gc(
    db: Optional[str] = typer.Option(None, "--db", help=DB_HELP),
    checkpoint_dir: Optional[str] = typer.Option(None, help=CKPT_DIR_HELP),
    dry_run: bool = typer.Option(False, "--dry-run", help="list what would be removed, remove nothing"),
    keep_unknown: Optional[bool] = typer.Option(
        None, "--keep-unknown/--remove-unknown",
        help="keep (or remove) the folders of studies this database does not hold; default: remove them only in "
             "the database's own default folder, keep them in one given by --checkpoint-dir or WQE_CHECKPOINT_DIR "
             "(several databases may share it)"),
) -> None:
    """Remove the checkpoint files no pending or running run owns (failed runs', deleted or recreated studies'),
    one line each, then a summary."""
    from wqe.store.engine import database_url
    from wqe.study.leftovers import collect
    from wqe.study.worker.settings import checkpoint_folder, default_checkpoint_folder

    _, session_factory = open_store(db)
    url = database_url(db)
    folder = checkpoint_folder(url, checkpoint_dir)
    if folder is None:
        fail("this database has no checkpoint folder (an in-memory SQLite): give --checkpoint-dir")
    if keep_unknown is None:  # a folder named by hand may be shared: another database's studies are not ours
        keep_unknown = folder != default_checkpoint_folder(url)
    try:
        removed = collect(session_factory, folder, dry_run=dry_run, keep_unknown=keep_unknown)
    except OSError as err:
        fail(f"cannot clean the checkpoint folder {folder}: {err.strerror or err}")
    verb = "would remove" if dry_run else "removed"
    for r in removed:
        typer.echo(f"{verb} {r.path}" + ("/" if r.folder else f" ({r.size} bytes)"))
    files = [r for r in removed if not r.folder]
    typer.echo(f"{folder}: {verb} {len(files)} checkpoint files ({sum(r.size for r in files)} bytes) and "
               f"{len(removed) - len(files)} study folders")


@study_app.command("create")
def study_create(
    spec: str = typer.Argument(..., help="spec name (studies/NAME.toml) or path to a .toml file"),
    name: Optional[str] = typer.Option(None, help="store the study under this name (default: the spec's)"),
    steps: Optional[int] = typer.Option(None, min=1, help="override steps per run (every env)"),
    runs: Optional[int] = typer.Option(None, min=1, help="override runs per cell (every env)"),
    db: Optional[str] = typer.Option(None, "--db", help=DB_HELP),
    allow_env_modules: bool = typer.Option(False, help=ALLOW_MODULES_HELP),
    no_estimate: bool = typer.Option(False, "--no-estimate", help="skip the estimate (a pilot of a few seconds "
                                     "per pack shape) that is printed in one line and recorded for the dashboard"),
) -> None:
    """Expand a study spec into ensembles and runs and store them (sampling random ensembles); then estimate
    its cost on this machine (``platform study estimate``, one line) and record it."""
    from wqe.study.create import create_study, load_spec
    from wqe.study.errors import QueueError
    from wqe.study.spec import SpecError
    from wqe.study.status import counts

    try:
        path, text, parsed = load_spec(spec, steps=steps, runs=runs, allow_env_modules=allow_env_modules)
    except SpecError as err:
        fail(str(err))
    overrides = {k: v for k, v in (("steps", steps), ("runs", runs), ("name", name)) if v is not None}
    _, session_factory = open_store(db, migrate=True)
    with session_factory() as s:
        try:
            study = create_study(s, name or path.stem, path.stem, text, parsed, overrides)
        except QueueError as err:
            fail(str(err))
        c = counts(s, study.id)
    typer.echo(f"created study {study.name!r}: {c['total']} runs")
    if not no_estimate:
        _record_estimate(session_factory, db, study, allow_env_modules)


def _record_estimate(session_factory, db: Optional[str], study, allow_env_modules: bool) -> None:  # noqa: ANN001
    """Estimate a study just created (default workers, packs, device and pilot), print its line and record it;
    a study that cannot be estimated says why in one line (it was created all the same)."""
    from wqe.study.errors import QueueError
    from wqe.study.estimate.estimator import estimate_study
    from wqe.study.estimate.record import record_estimate

    if allow_env_modules:  # the spec's modules were trusted at creation: its pilot may import them too
        allow_worker_modules(_spec_modules(study))
    try:
        est = estimate_study(session_factory, study.name, worker_count(0, False), "cpu",
                             checkpoint_every=_checkpoint_every(db), progress=lambda line: typer.echo(line, err=True))
    except QueueError as err:
        typer.echo(f"note: no estimate: {err}", err=True)
        return
    except Exception as err:  # noqa: BLE001 - the study is stored: an estimate that fails must not fail create
        from wqe.envs import first_line
        from wqe.store.engine import mask_urls

        typer.echo(f"note: no estimate: {type(err).__name__}: {mask_urls(first_line(err))}", err=True)
        return
    typer.echo(est.summary())
    with session_factory() as s:
        record_estimate(s, study.id, est)


def _spec_modules(study) -> list[str]:  # noqa: ANN001
    """The modules outside wqe a stored study's tasks name."""
    from wqe.envs import internal, named_modules
    from wqe.stored_spec import StoredSpec

    spec = StoredSpec.of(study)
    return [m for m in named_modules(list(spec.envs), study.spec.get("env_modules", ())) if not internal(m)]


def _checkpoint_every(db: Optional[str], every: Optional[float] = None) -> float:
    """The workers' checkpoint interval in seconds (0: off), as ``study run`` would take it."""
    settings = checkpoint_options(db, None, every)
    return settings.every_s if settings.folder is not None else 0.0


@study_app.command("estimate")
def study_estimate(
    name: str = typer.Argument(..., help="study name"),
    workers: Optional[int] = typer.Option(None, help="worker processes to plan for (default: this machine's "
                                          "cores); any number, as on a cluster"),
    device: Literal["cpu", "cuda"] = typer.Option("cpu", help="where the pilot (and the workers) train"),
    pilot_seconds: float = typer.Option(3.0, help="seconds of training the pilot times per pack shape"),
    pack: int = typer.Option(8, help=PACK_HELP + "; as 'study run --pack'"),
    checkpoint_every: Optional[float] = typer.Option(None, help=CKPT_EVERY_HELP),
    as_json: bool = typer.Option(False, "--json", help='print {"cpu_hours", "wall_seconds", "peak_memory_mb", '
                                 '"checkpoint_mb", "machine"} only'),
    db: Optional[str] = typer.Option(None, "--db", help=DB_HELP),
    env_module: list[str] = typer.Option([], "--env-module", help=ENV_MODULE_HELP),
) -> None:
    """Estimate what a created study's work left costs on this machine: CPU-hours, wall time on N workers (the
    queue's packs, the longest pack's tail counted), peak memory per worker and checkpoint disk, from a pilot of
    a few seconds per pack shape of its own runs. Writes nothing (docs/studies.md, "Estimating a study")."""
    from wqe.study.errors import QueueError
    from wqe.study.estimate.estimator import estimate_study
    from wqe.study.estimate.model import duration_text

    if workers is not None and workers < 1:
        fail(f"--workers must be 1 or more, got {workers}")
    if not pilot_seconds > 0 or pilot_seconds > 600:
        fail(f"--pilot-seconds must be above 0 and at most 600, got {pilot_seconds:g}")
    if pack < 1:
        fail(f"--pack must be 1 or more, got {pack}")
    allow_worker_modules(env_module)
    n = workers if workers is not None else worker_count(0, False)
    _, session_factory = open_store(db)
    every = _checkpoint_every(db, checkpoint_every)
    try:
        est = estimate_study(session_factory, name, n, device, pilot_seconds, pack, every,
                             progress=None if as_json else lambda line: typer.echo(line, err=True))
    except QueueError as err:
        fail(str(err))
    if as_json:
        typer.echo(json.dumps(est.as_json()))
        return
    if est.runs == 0:
        typer.echo(f"study {name!r} has no pending runs and no tuner to queue more: nothing left to estimate")
        return
    typer.echo(f"study {name!r}: {est.runs} runs left in {est.packs} packs of up to {est.pack}; piloted "
               f"{est.piloted} of {est.shapes} pack shapes in {est.pilot_seconds:.1f} s on {est.machine}")
    typer.echo(f"  CPU time     {est.cpu_hours:.3g} CPU-hours")
    typer.echo(f"  wall time    {duration_text(est.wall_seconds)} on {n} workers (longest pack "
               f"{duration_text(est.longest_pack_s)})")
    typer.echo(f"  memory       {est.peak_memory_mb:.0f} MB per worker at the peak (full replay buffers)")
    why = " (checkpoints are off)" if not every else \
        f" (no pack outlives the {every:g} s checkpoint interval)" if est.checkpoint_mb == 0 else ""
    typer.echo(f"  checkpoints  {est.checkpoint_mb:.0f} MB on disk at the peak{why}")


@study_app.command("run")
def study_run(
    name: str = typer.Argument(..., help="study name"),
    workers: int = typer.Option(0, min=0, help="worker processes (default and cap: the machine's cores)"),
    oversubscribe: bool = typer.Option(False, help="allow more worker processes than cores (e.g. GPU workers "
                                       "that wait on the device)"),
    device: str = typer.Option("cpu", help="cpu or cuda for the workers"),
    pack: int = typer.Option(8, min=1, help=PACK_HELP + "; at most pending runs / workers"),
    checkpoint_every: Optional[float] = typer.Option(None, min=0, help=CKPT_EVERY_HELP),
    checkpoint_dir: Optional[str] = typer.Option(None, help=CKPT_DIR_HELP),
    executor: Literal["local", "ray"] = typer.Option("local", help="local: worker processes on this machine; "
                                                     "ray: Ray actors on a Ray cluster (the ray extra)"),
    address: Optional[str] = typer.Option(None, help="Ray cluster to join (auto, ray://host:10001); default: "
                                          "$RAY_ADDRESS if set, else start a local one (--executor ray)"),
    gpus_per_worker: float = typer.Option(0.0, min=0, help="GPUs (a fraction shares one) each Ray worker asks "
                                          "for; above 0 the workers train on cuda (--executor ray)"),
    db: Optional[str] = typer.Option(None, "--db", help=DB_HELP),
    env_module: list[str] = typer.Option([], "--env-module", help=ENV_MODULE_HELP),
) -> None:
    """Train a study's unfinished runs with a pool of workers (local processes or Ray actors), showing live
    progress."""
    from wqe.store.engine import database_url
    from wqe.study.launch import local_executor, prepare_run
    from wqe.study.remaining import pack_size
    from wqe.study.worker.signals import stop_signals_as_ctrl_c

    stop_signals_as_ctrl_c()  # docker stop, systemd, a SLURM time limit: the same graceful stop as Ctrl-C
    allow_worker_modules(env_module)
    _, session_factory = open_store(db, migrate=True)
    study = find_study(session_factory, name)
    checkpoints = checkpoint_options(db, checkpoint_dir, checkpoint_every)
    expected = prepare_run(session_factory, study)
    pool = None
    if executor == "ray" and expected:
        pool = _ray(database_url(db), study.id, workers or None, address, gpus_per_worker, device, checkpoints)
    n_workers = pool.workers if pool is not None else worker_count(workers, oversubscribe)
    pack = pack_size(pack, expected, n_workers)
    if expected == 0:
        typer.echo(f"study {study.name!r} has no pending runs")
        print_status(session_factory, study)
        return
    if pool is None:
        pool = local_executor(database_url(db), [study.id], n_workers, device, pack, checkpoints)
    pool.pack = pack
    _run_live(session_factory, study, pool)
    typer.echo("")
    print_status(session_factory, study)


def _run_live(session_factory, study, pool) -> None:  # noqa: ANN001
    """Run the executor under the live table; Ctrl-C stops it (exit code 130), a failed Ray pool is one line."""
    from rich.live import Live

    def render():  # noqa: ANN202
        return live_table(session_factory, study, pool.workers, pool.where, pool.pack)

    try:
        with Live(render(), refresh_per_second=2, transient=False) as live:
            try:
                pool.run(on_tick=lambda: live.update(render()))
            except RuntimeError as err:  # RayWorkersFailed, or the database gone for good
                if pool.where == "":
                    raise
                fail(str(err).splitlines()[0])
    except KeyboardInterrupt:
        typer.echo("\nstopped: unfinished runs went back to the queue; run this command again to resume")
        raise typer.Exit(130)
    finally:
        pool.close()


def _ray(url: str, study_id: int, workers: Optional[int], address: Optional[str], gpus: float, device: str,
         checkpoints):  # noqa: ANN001, ANN202
    """The study's workers as Ray actors, or a one-line error (no Ray, a cluster that does not answer)."""
    from wqe.study.launch import ray_executor

    try:
        from wqe.study.ray_executor import RayMissing
    except ImportError as err:  # pragma: no cover
        fail(str(err))
    try:
        return ray_executor(url, [study_id], workers, address, gpus, device, checkpoints)
    except RayMissing as err:
        fail(str(err))
    except (ConnectionError, ValueError, RuntimeError) as err:
        fail(f"cannot use the Ray cluster {address or '(local)'}: {str(err).splitlines()[0] if str(err) else err}")


@study_app.command("list")
def study_list(db: Optional[str] = typer.Option(None, "--db", help=DB_HELP)) -> None:
    """List the studies in the database with their progress."""
    from sqlalchemy import select

    from wqe.store.models import Study
    from wqe.study.status import counts

    _, session_factory = open_store(db)
    with session_factory() as s:
        studies = s.scalars(select(Study).order_by(Study.id)).all()
        if not studies:
            typer.echo("no studies")
        for st in studies:
            c = counts(s, st.id)
            typer.echo(f"{st.name:<30} spec {st.spec_name:<20} {c['done']}/{c['total']} done, "
                       f"{c['running']} running, {c['failed']} failed")


@study_app.command("status")
def study_status(
    name: str = typer.Argument(..., help="study name"),
    as_json: bool = typer.Option(False, "--json", help="print JSON"),
    db: Optional[str] = typer.Option(None, "--db", help=DB_HELP),
) -> None:
    """Show a study's progress and its failed runs."""
    _, session_factory = open_store(db)
    study = find_study(session_factory, name)
    if as_json:
        typer.echo(json.dumps(status_dict(session_factory, study), indent=1))
    else:
        print_status(session_factory, study)


@study_app.command("copy")
def study_copy(
    name: str = typer.Argument(..., help="study name"),
    source: str = typer.Option(..., "--from", help="database URL the study is in"),
    dest: str = typer.Option(..., "--to", help="database URL to copy it into (its schema is created if needed)"),
) -> None:
    """Copy a study (spec, runs, members, curves, W traces, states) to another database, checked row by row."""
    from sqlalchemy.exc import SQLAlchemyError

    from wqe.study.errors import QueueError
    from wqe.study.transfer import copy_study

    _, src = open_store(source)
    _, dst = open_store(dest, migrate=True)
    with src() as a, dst() as b:
        try:
            report = copy_study(a, b, name)
        except QueueError as err:
            fail(str(err))
        except SQLAlchemyError as err:  # the destination's transaction was rolled back: nothing was written
            why = str(getattr(err, "orig", None) or err).splitlines()[0]
            fail(f"copy of study {name!r} failed, nothing was written: {why}")
    c = report.counts
    typer.echo(f"copied study {name!r}: {c['runs']} runs, {c['ensembles']} ensembles, {c['members']} members, "
               f"{c['episode_returns']} episode returns, {c['test_points']} test points; counts match"
               + ("" if report.kept_ids else "; ids were taken there, so rows got new ids")
               + (f"; {report.requeued} running runs copied as pending" if report.requeued else ""))


@study_app.command("export")
def study_export(
    name: str = typer.Argument(..., help="study name"),
    table: str = typer.Option(..., help="one of the export tables (docs/studies.md): regret, regret_groups, "
                              "regret_env, regret_groups_env, final, paired, paired_groups, equivalence, robust, "
                              "credit, credit_curve, runs, curves, weights, tuning, trials (tuning studies)"),
    out: str = typer.Option(..., help="CSV file to write, or - for stdout"),
    db: Optional[str] = typer.Option(None, "--db", help=DB_HELP),
) -> None:
    """Export a study table as CSV (column names in docs/studies.md)."""
    from wqe.analysis import exports as T  # noqa: N812

    if table not in T.EXPORTS:
        fail(f"unknown table {table!r}: choose one of {', '.join(T.EXPORTS)}")
    _, session_factory = open_store(db)
    study = find_study(session_factory, name)
    with session_factory() as s:
        columns, rows = T.export_table(s, study, table)
    fh = sys.stdout if out == "-" else open(out, "w", newline="")
    try:
        T.write_csv(fh, columns, rows)
    finally:
        if fh is not sys.stdout:
            fh.close()
    if out != "-":
        typer.echo(f"wrote {len(rows)} rows to {out}")


@study_app.command("report")
def study_report(
    name: str = typer.Argument(..., help="study name"),
    out: Path = typer.Option(..., help="folder to write into (created if needed)"),
    db: Optional[str] = typer.Option(None, "--db", help=DB_HELP),
) -> None:
    """Write a study's tables (Markdown and CSV) and figures (SVG and PNG) into a folder, with an index."""
    from wqe.report import write_report

    _, session_factory = open_store(db)
    study = find_study(session_factory, name)
    with session_factory() as s:
        try:
            files = write_report(s, study, out)
        except OSError as err:
            fail(f"cannot write the report into {out}: {err.strerror or err}")
    typer.echo(f"wrote {len(files)} files to {out} (index: {out / 'README.md'})")


@study_app.command("plan")
def study_plan(
    name: str = typer.Argument(..., help="study name (finished, or a pilot with some finished pairs)"),
    effect: float = typer.Option(..., help="the mean paired difference to detect, in return units"),
    power: float = typer.Option(0.8, help="the chance of detecting it"),
    alpha: float = typer.Option(0.05, help="the level of the two-sided paired t-test"),
    as_json: bool = typer.Option(False, "--json", help="print JSON"),
    db: Optional[str] = typer.Option(None, "--db", help=DB_HELP),
) -> None:
    """Pairs per cell a paired t-test needs to detect --effect, from the spread of the study's paired
    differences, and the effect its current pairs detect (docs/studies.md, "Power plan")."""
    import math

    from wqe.analysis import exports
    from wqe.analysis.power import PLAN_COLUMNS, check_targets, plan_rows
    from wqe.analysis.tables import pair_unit
    from wqe.report import markdown_table
    from wqe.stored_spec import StoredSpec

    try:
        check_targets(power, alpha)
    except ValueError as err:
        fail(str(err))
    if not (effect > 0 and math.isfinite(effect)):
        fail(f"--effect must be a positive number of return units (got {effect})")
    _, session_factory = open_store(db)
    study = find_study(session_factory, name)
    # A cell's pairs are its matched runs (fixed groups: paired_groups) or, with random ensembles, the env's
    # ensembles (paired): the unit whose count a spec's runs or ensembles sets.
    table = "paired_groups" if pair_unit(StoredSpec.of(study)) == "run" else "paired"
    with session_factory() as s:
        rows = [r for r in exports.study_tables(s, study, (table,))[table] if r["n"] >= 2]
    if not rows:
        fail(f"study {study.name!r} has no comparison with 2 finished pairs yet: nothing to measure the spread on")
    plan = plan_rows(rows, effect, power, alpha)
    if as_json:
        finite = [{k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in r.items()} for r in plan]
        typer.echo(json.dumps({"study": study.name, "table": table, "effect": effect, "power": power,
                               "alpha": alpha, "rows": finite}, indent=1))
        return
    typer.echo(f"study {study.name}: pairs per cell for a two-sided paired t-test at alpha {alpha} to detect a mean "
               f"difference of {effect} with power {power}, from each {table} row's sd of the paired differences "
               "(pairs_needed empty: more than 10^7)")
    columns = [c for c in PLAN_COLUMNS if c != "group" or table == "paired_groups"]
    typer.echo(markdown_table(columns, plan), nl=False)
