"""The ``platform`` command line."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, Literal, Optional

import typer

from wqe.rl.config import TrainConfig
from wqe.vocab import Mode, Strategy

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="wqe: Online Weighted Q-Ensembles of DDPG members, and studies of them.")

@app.callback()
def _configure(log_level: Literal["debug", "info", "warning", "error"] = typer.Option(
        "warning", "--log-level", envvar="WQE_LOG_LEVEL", case_sensitive=False,
        help="what the package logs to stderr (info: claims, retries, reaped runs, lost leases)")) -> None:
    """Set up logging once for every command (worker processes inherit WQE_LOG_LEVEL)."""
    from wqe.logs import export_level

    export_level(log_level)


def _field(name: str, **kw: Any) -> Any:
    """A ``platform train`` option whose default and help are TrainConfig's field: one source of truth."""
    f = TrainConfig.model_fields[name]
    return typer.Option(f.default, help=f.description, **kw)


def fail(message: str, code: int = 2) -> None:
    """Print a one-line error and exit with ``code``."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def load_toml(path: Path) -> dict[str, Any]:
    """Read a TOML file, turning I/O and syntax problems into one-line errors."""
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        fail(f"{path}: no such file")
    except tomllib.TOMLDecodeError as err:
        fail(f"{path}: not valid TOML: {err}")
    return {}


def members_from_toml(path: Path) -> list:
    """Members from a TOML file: ``[defaults]`` (optional) merged into each ``[[members]]`` table."""
    from wqe.rl.config import ConfigError, member_from_dict

    data = load_toml(path)
    unknown = set(data) - {"members", "defaults"}
    if unknown:
        fail(f"{path}: unknown top-level key(s) {', '.join(sorted(unknown))}: expected [defaults] and [[members]]")
    rows = data.get("members")
    if not isinstance(rows, list) or not rows:
        fail(f"{path}: needs at least one [[members]] table")
    defaults = data.get("defaults", {})
    try:
        return [member_from_dict({**defaults, **row}, f"{path}: member {i}") for i, row in enumerate(rows)]
    except ConfigError as err:
        fail(str(err))
    return []


@app.command()
def train(
    env: str = _field("env"),
    env_module: list[str] = typer.Option([], "--env-module", help="a module to import first, which registers "
                                         "your own task with gymnasium (repeatable)"),
    group: Optional[str] = typer.Option(None, help="member group: a paper preset (3good, 1good1bad, 1good2bad, "
                                        "1good3bad, 1good7bad, best_single), or for any task random (--size "
                                        "members drawn from Table 1 with --seed), modern or paper-good; "
                                        "default 1good3bad where the task has presets, else modern "
                                        "(platform presets --env ENV shows them)"),
    size: int = typer.Option(4, min=1, max=64, help="members of --group random"),
    members: Optional[Path] = typer.Option(None, help="TOML file with \\[\\[members]] tables, instead of --group"),
    aggregation: Strategy = _field("aggregation"),
    mode: Mode = _field("mode"),
    steps: int = _field("steps", min=1),
    seed: int = _field("seed", min=0),
    seeds: int = typer.Option(1, min=1, help="train this many seeds (seed, seed+1, ...) in lockstep in this process"),
    layout: Literal["group", "pad"] = typer.Option("group",
                               help="group: one stacked program per member architecture; pad: ReLU "
                               "members of one schedule zero-padded into one (exact, sometimes faster)"),
    test_interval: int = _field("test_interval", min=1),
    test_steps: Optional[int] = _field("test_steps", min=1),
    vector_env: Literal["sync", "async"] = _field("vector_env"),
    precision: Literal["fp32", "bf16"] = _field("precision"),
    metric_window: int = _field("metric_window", min=1),
    td_units: Literal["scaled", "env"] = _field("td_units"),
    weight_lr: float = _field("weight_lr"),
    member_epsilon: float = _field("member_epsilon", min=0.0, max=1.0),
    random_start: bool = typer.Option(False, help="pendulum: uniform random training starts, as GRL trains "
                                      "(test episodes always start hanging down)"),
    device: str = typer.Option("auto", help="auto, cpu or cuda"),
    threads: int = typer.Option(1, help="torch CPU threads (1 keeps runs reproducible and parallel-friendly)"),
    out: Optional[Path] = typer.Option(None, help="write curves, W trace and action counts as JSON here"),
    progress: bool = typer.Option(True, help="show a progress bar"),
) -> None:
    """Train one ensemble (or several seeds of it in lockstep) and print the final performance."""
    import torch

    from wqe.envs import half_range, make_env, resolve_env
    from wqe.rl.config import ConfigError, train_config
    from wqe.rl.trainer import train_runs
    from wqe.study.sampling import members_for

    try:
        cfg = train_config(env=env, env_modules=tuple(env_module), aggregation=aggregation, mode=mode, steps=steps,
                           seed=seed, test_interval=test_interval, test_steps=test_steps, metric_window=metric_window,
                           td_units=td_units, weight_lr=weight_lr, member_epsilon=member_epsilon,
                           vector_env=vector_env, precision=precision,
                           env_options={"random_start": True} if random_start else {})
    except (ConfigError, ValueError) as err:
        fail(str(err))
    info = resolve_env(cfg.env, cfg.env_modules)
    if random_start and info.key != "pendulum":
        fail("--random-start is an option of the pendulum swing-up only")
    try:  # a task that cannot be made, or has spaces wqe does not support, fails here in one line
        probe = make_env(cfg.env, cfg.env_modules, **cfg.env_options)
    except ValueError as err:
        fail(str(err))
    half = half_range(probe.action_space)  # scales a generic group's noise; the probe is made once
    probe.close()
    if members is not None:
        member_list = members_from_toml(members)
    else:
        try:
            group, member_list = members_for(info.key, group, seed, size, half)
        except ValueError as err:
            fail(str(err))
        typer.echo(f"members: group {group} ({len(member_list)} member{'' if len(member_list) == 1 else 's'})")
    if threads < 1:
        fail("--threads must be at least 1")
    cfgs = [cfg.model_copy(update={"seed": seed + k}) for k in range(seeds)]
    torch.set_num_threads(threads)

    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    columns = [TextColumn("ep {task.fields[ep]:>5}"), BarColumn(), TextColumn("{task.completed:>8.0f}/{task.total:.0f} steps"),
               TextColumn("test {task.fields[test]:>10}"), TextColumn("{task.fields[sps]:>6} steps/s"),
               TimeElapsedColumn(), TimeRemainingColumn()]
    with Progress(*columns, disable=not progress, transient=False) as bar:
        task = bar.add_task("train", total=cfg.steps, ep=0, test="-", sps="-")

        class Reporter:  # the first run's progress stands for the pack (its runs move in lockstep)
            def on_episode(self, rec: Any) -> None:
                sps = rec.step / max(bar.tasks[0].elapsed or 1e-9, 1e-9)
                bar.update(task, completed=min(rec.step, cfg.steps), ep=rec.episode, sps=f"{sps:.0f}")

            def on_test(self, point: Any) -> None:
                bar.update(task, test=f"{point.ret:.1f}")

        try:
            results = train_runs(cfgs, [member_list] * seeds, device=device,
                                 callbacks=[Reporter()] + [None] * (seeds - 1), layout=layout)  # type: ignore[arg-type]
        except ValueError as err:
            fail(str(err))
    for c, result in zip(cfgs, results):
        prefix = f"seed {c.seed}: " if seeds > 1 else ""
        if result.error is not None:
            typer.echo(f"{prefix}failed after {result.steps} steps: {result.error}", err=True)
            continue
        typer.echo(f"{prefix}performance (mean of last {cfg.metric_window} test returns): {result.performance:.3f}")
        typer.echo(f"{prefix}final W: {', '.join(f'{w:.3f}' for w in result.tests[-1].weights)}")
    if seeds > 1 and all(r.error is None for r in results):
        from wqe.analysis.stats import mean_ci

        est = mean_ci([r.performance for r in results])
        typer.echo(f"mean over {seeds} seeds: {est.mean:.3f} (95% CI {est.ci_low:.3f} to {est.ci_high:.3f})")
    if out is not None:
        data = results[0].to_dict() if seeds == 1 else {"runs": [r.to_dict() for r in results]}
        out.write_text(json.dumps(data, indent=1))
        typer.echo(f"wrote {out}")
    if any(r.error is not None for r in results):
        raise typer.Exit(1)


@app.command()
def envs() -> None:
    """List the paper's tasks and their aliases (any gymnasium task with a Box action space runs too)."""
    from wqe.envs import ENVS

    notes = {"cartpole": "GRL's dynamics, as the paper ran them", "cartpole-corrected": "textbook physics"}
    for env_id, info in ENVS.items():
        note = f"  ({notes[info.key]})" if info.key in notes else ""
        typer.echo(f"{env_id:<32} alias {info.key:<18} episode {info.episode_steps} steps{note}")
    typer.echo("any other gymnasium id with a Box action space also runs (e.g. Hopper-v5, Walker2d-v5, "
               "InvertedPendulum-v5), and a task of your own as module:EnvId or with --env-module")


@app.command("presets")
def list_presets(env: Optional[str] = typer.Option(None, help="show the groups a run of this task can use, "
                                                   "and which one platform train uses by default"),
                 env_module: list[str] = typer.Option([], "--env-module", help="a module that registers the task"),
                 seed: int = typer.Option(0, help="the seed of the random group's draw"),
                 size: int = typer.Option(4, min=1, max=64, help="members of the random group")) -> None:
    """List the paper's preset member groups per env, or what a given task would use."""
    from wqe.envs import action_half_range, resolve_env
    from wqe.rl import presets
    from wqe.study.sampling import members_for

    if env is not None:
        try:
            key = resolve_env(env, tuple(env_module)).key
            half = action_half_range(env, tuple(env_module))
        except ValueError as err:
            fail(str(err))
        default = members_for(key)[0]
        names = (presets.GROUP_NAMES if key in presets.preset_envs() else ()) + presets.GENERIC_GROUPS
        for name in names:
            label = f"random, {size} members drawn from Table 1 with seed {seed}" if name == "random" else name
            typer.echo(f"{key} {label}{'  (platform train default)' if name == default else ''}:")
            for m in members_for(key, name, seed, size, half)[1]:
                typer.echo(f"    [{m.role or '-':>4}] {m.short()} tau{m.tau:g} ou_sigma{m.ou_sigma:g}")
        return
    for env_key in presets.preset_envs():
        if env_key in presets.PRESETS_OF:
            typer.echo(f"{env_key}: the {presets.PRESETS_OF[env_key]} groups")
            continue
        for name in presets.GROUP_NAMES:
            typer.echo(f"{env_key} {name}:")
            for m in presets.group(env_key, name):
                typer.echo(f"    [{m.role or '-':>4}] {m.short()}")


study_app = typer.Typer(no_args_is_help=True, help="Create, run, inspect and export hyperparameter studies.")
app.add_typer(study_app, name="study")
db_app = typer.Typer(no_args_is_help=True, help="Database schema management.")
app.add_typer(db_app, name="db")

DB_HELP = "database URL (default: $WQE_DB, else sqlite:///wqe.db)"
CKPT_EVERY_HELP = ("seconds between a run's checkpoints (default: $WQE_CHECKPOINT_SECONDS, else 600; 0: off); an "
                   "interrupted run resumes from its last one, bit for bit")
CKPT_DIR_HELP = ("folder of the runs' checkpoints (default: $WQE_CHECKPOINT_DIR, else beside the SQLite file; on a "
                 "cluster, a path every worker host shares)")
PACK_HELP = ("runs of one ensemble a worker trains together in lockstep in one process (1: one at a time); "
             "each run needs its own replay buffer, e.g. 168 MB for 1M HalfCheetah steps")


def _store(db: Optional[str], migrate: bool = False):  # noqa: ANN202
    """An engine and session factory for ``db``; one-line errors for a bad URL or an unreachable database."""
    from wqe.store.engine import StoreError, check_schema, make_engine, sessions, upgrade

    try:
        engine = make_engine(db)
        if migrate:
            upgrade(engine)
        else:
            check_schema(engine)
    except StoreError as err:
        fail(str(err))
    return engine, sessions(engine)


def _get_study(session_factory, name: str):  # noqa: ANN001, ANN202
    from wqe.study.queue import QueueError, get_study

    with session_factory() as s:
        try:
            return get_study(s, name)
        except QueueError as err:
            fail(str(err))


@db_app.command("upgrade")
def db_upgrade(db: Optional[str] = typer.Option(None, "--db", help=DB_HELP)) -> None:
    """Create or migrate the database schema to this version (the one schema owner)."""
    from wqe.store.engine import current_revision

    engine, _ = _store(db, migrate=True)
    typer.echo(f"schema at revision {current_revision(engine)}")


@study_app.command("create")
def study_create(
    spec: str = typer.Argument(..., help="spec name (studies/NAME.toml) or path to a .toml file"),
    name: Optional[str] = typer.Option(None, help="store the study under this name (default: the spec's)"),
    steps: Optional[int] = typer.Option(None, min=1, help="override steps per run (every env)"),
    runs: Optional[int] = typer.Option(None, min=1, help="override runs per cell (every env)"),
    db: Optional[str] = typer.Option(None, "--db", help=DB_HELP),
) -> None:
    """Expand a study spec into ensembles and runs and store them (sampling random ensembles)."""
    from wqe.study.queue import QueueError, create_study
    from wqe.study.spec import SpecError, apply_overrides, check_envs, find_spec, parse_spec

    try:
        path = find_spec(spec)
        text = path.read_text()
        parsed = apply_overrides(parse_spec(text, str(path)), steps=steps, runs=runs)
        check_envs(parsed, str(path))
    except SpecError as err:
        fail(str(err))
    overrides = {k: v for k, v in (("steps", steps), ("runs", runs), ("name", name)) if v is not None}
    _, session_factory = _store(db, migrate=True)
    with session_factory() as s:
        try:
            study = create_study(s, name or path.stem, path.stem, text, parsed, overrides)
        except QueueError as err:
            fail(str(err))
        from wqe.study.status import counts

        c = counts(s, study.id)
    typer.echo(f"created study {study.name!r}: {c['total']} runs")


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
                                          "start a local one (--executor ray)"),
    gpus_per_worker: float = typer.Option(0.0, min=0, help="GPUs (a fraction shares one) each Ray worker asks "
                                          "for; above 0 the workers train on cuda (--executor ray)"),
    db: Optional[str] = typer.Option(None, "--db", help=DB_HELP),
) -> None:
    """Train a study's unfinished runs with a pool of workers (local processes or Ray actors), showing live
    progress."""
    from rich.live import Live
    from rich.table import Table

    from wqe.store.engine import database_url
    from wqe.study import queue
    from wqe.study.status import counts
    from wqe.study.worker import run_pool

    _, session_factory = _store(db, migrate=True)
    study = _get_study(session_factory, name)
    checkpoints = _checkpoints(db, checkpoint_dir, checkpoint_every)
    with session_factory() as s:
        queue.reap(s)
        pending = counts(s, study.id)["pending"]
        if study.spec.get("kind") == "tuning":
            from wqe.study import tuning

            tuning.advance(session_factory, [study.id])  # trials that ended while no worker ran: tell, ask more
            # Trials to come count too: each unfinished stream keeps a batch in flight (and with none pending
            # now, the workers wait for trials training elsewhere and go on).
            pending = max(counts(s, study.id)["pending"],
                          tuning.open_streams(s, [study.id]) * int(study.spec["tuning"]["parallel"]))
    ray_pool = None
    if executor == "ray" and pending:
        ray_pool = _ray_pool(database_url(db), study.id, workers or None, address, gpus_per_worker, device, checkpoints)
    n_workers = ray_pool.workers if ray_pool is not None else _worker_count(workers, oversubscribe)
    pack = max(1, min(pack, -(-pending // n_workers)))  # ceil: no worker idles while another holds a big pack

    def render() -> Table:
        st = _status(session_factory, study)
        c = st.runs
        where = " on Ray" if ray_pool is not None else ""
        t = Table(title=f"study {study.name} ({n_workers} workers{where}, up to {pack} runs per pack)")
        for col in ("done", "running", "failed", "pending", "total", "steps/s", "ETA"):
            t.add_column(col, justify="right")
        t.add_row(str(c["done"]), str(c["running"]), str(c["failed"]), str(c["pending"]), str(c["total"]),
                  f"{st.steps_per_second or 0:.0f}", _eta(st.eta_seconds))
        return t

    if pending == 0:
        typer.echo(f"study {study.name!r} has no pending runs")
        _print_status(session_factory, study)
        return
    try:
        with Live(render(), refresh_per_second=2, transient=False) as live:
            if ray_pool is not None:
                from wqe.study.ray_executor import RayWorkersFailed

                ray_pool.pack = pack
                try:
                    ray_pool.run(on_tick=lambda: live.update(render()))
                except (RayWorkersFailed, RuntimeError) as err:
                    fail(str(err).splitlines()[0])
            else:
                run_pool(database_url(db), [study.id], n_workers, device=device,
                         on_tick=lambda: live.update(render()), pack=pack, checkpoints=checkpoints)
    except KeyboardInterrupt:
        typer.echo("\nstopped: unfinished runs went back to the queue; run this command again to resume")
        raise typer.Exit(130)
    finally:
        if ray_pool is not None:
            ray_pool.close()
    typer.echo("")
    _print_status(session_factory, study)


def _ray_pool(url: str, study_id: int, workers: Optional[int], address: Optional[str], gpus: float, device: str,
              checkpoints):  # noqa: ANN001, ANN202
    """The study's workers as Ray actors, or a one-line error (no Ray, a cluster that does not answer)."""
    try:
        from wqe.study.ray_executor import RayExecutor, RayMissing
    except ImportError as err:  # pragma: no cover
        fail(str(err))
    try:
        return RayExecutor(url, [study_id], workers, address, gpus, device=device, checkpoints=checkpoints)
    except RayMissing as err:
        fail(str(err))
    except (ConnectionError, ValueError, RuntimeError) as err:
        fail(f"cannot use the Ray cluster {address or '(local)'}: {str(err).splitlines()[0] if str(err) else err}")


def _checkpoints(db: Optional[str], folder: Optional[str], every: Optional[float]):  # noqa: ANN202
    """The workers' checkpoint settings, or a one-line error."""
    from wqe.rl.config import ConfigError
    from wqe.study.worker import checkpoint_settings

    try:
        return checkpoint_settings(db, folder, every)
    except ConfigError as err:
        fail(str(err))


def _worker_count(asked: int, oversubscribe: bool) -> int:
    """Worker processes to start: ``asked`` (0: one per core), capped at the cores unless ``oversubscribe``.

    Each worker is a one-thread process; more of them than cores only slows every run down."""
    import os

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if asked == 0:
        return cores
    if asked > cores and not oversubscribe:
        typer.echo(f"note: {asked} workers asked for, {cores} cores here: starting {cores} "
                   "(--oversubscribe to start them all)", err=True)
        return cores
    return asked


def _status(session_factory, study):  # noqa: ANN001, ANN202
    from wqe.study.status import study_status

    with session_factory() as s:
        return study_status(s, study)


def _status_dict(session_factory, study) -> dict:  # noqa: ANN001
    """``study status --json``: the shared status (wqe.study.status) plus the stored overrides."""
    from dataclasses import asdict

    return {**asdict(_status(session_factory, study)), "overrides": study.overrides}


def _eta(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    return f"{seconds / 60:.1f} min" if seconds < 5400 else f"{seconds / 3600:.1f} h"


def _print_status(session_factory, study) -> None:  # noqa: ANN001
    st = _status(session_factory, study)
    c = st.runs
    typer.echo(f"{st.name}: {c['done']} done, {c['running']} running, {c['failed']} failed, "
               + (f"{c['pruned']} pruned, " if c["pruned"] else "")
               + f"{c['pending']} pending of {c['total']} runs; {st.steps_done}/{st.steps_total} steps"
               + (f"; ETA {_eta(st.eta_seconds)}" if c["running"] else ""))
    for t in st.tuners:
        typer.echo(f"  tuner {t.tuner}: {t.finished}/{t.seeds} seeds finished; {t.queued}/{t.trials * t.seeds} "
                   f"trials queued, {t.complete} complete, {t.pruned} pruned, {t.failed} failed; "
                   f"{t.retrains} retrain runs")
    for f in st.failed[:10]:
        typer.echo(f"  failed run {f.run_id} ({f.env} {f.group} {f.aggregation} {f.mode} seed {f.seed}): {f.error}")


@study_app.command("list")
def study_list(db: Optional[str] = typer.Option(None, "--db", help=DB_HELP)) -> None:
    """List the studies in the database with their progress."""
    from sqlalchemy import select

    from wqe.store.models import Study
    from wqe.study.status import counts

    _, session_factory = _store(db)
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
    _, session_factory = _store(db)
    study = _get_study(session_factory, name)
    if as_json:
        typer.echo(json.dumps(_status_dict(session_factory, study), indent=1))
    else:
        _print_status(session_factory, study)


@study_app.command("copy")
def study_copy(
    name: str = typer.Argument(..., help="study name"),
    source: str = typer.Option(..., "--from", help="database URL the study is in"),
    dest: str = typer.Option(..., "--to", help="database URL to copy it into (its schema is created if needed)"),
) -> None:
    """Copy a study (spec, runs, members, curves, W traces, states) to another database, checked row by row."""
    from wqe.study.queue import QueueError
    from wqe.study.transfer import copy_study

    _, src = _store(source)
    _, dst = _store(dest, migrate=True)
    from sqlalchemy.exc import SQLAlchemyError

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
                              "final, paired, robust, curves, weights, tuning, trials (tuning studies)"),
    out: str = typer.Option(..., help="CSV file to write, or - for stdout"),
    db: Optional[str] = typer.Option(None, "--db", help=DB_HELP),
) -> None:
    """Export a study table as CSV (column names in docs/studies.md)."""
    from wqe.analysis import exports as T  # noqa: N812

    if table not in T.EXPORTS:
        fail(f"unknown table {table!r}: choose one of {', '.join(T.EXPORTS)}")
    _, session_factory = _store(db)
    study = _get_study(session_factory, name)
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

    _, session_factory = _store(db)
    study = _get_study(session_factory, name)
    with session_factory() as s:
        try:
            files = write_report(s, study, out)
        except OSError as err:
            fail(f"cannot write the report into {out}: {err.strerror or err}")
    typer.echo(f"wrote {len(files)} files to {out} (index: {out / 'README.md'})")


@app.command()
def worker(
    db: Optional[str] = typer.Option(None, "--db", help=DB_HELP),
    processes: int = typer.Option(1, min=1, help="worker processes on this host (capped at its cores)"),
    oversubscribe: bool = typer.Option(False, help="allow more processes than cores (e.g. GPU workers)"),
    study: Optional[str] = typer.Option(None, help="only this study (default: every study in the database)"),
    forever: bool = typer.Option(False, help="keep polling for new runs instead of exiting when the queue is empty"),
    device: str = typer.Option("cpu", help="cpu or cuda"),
    pack: int = typer.Option(8, min=1, help=PACK_HELP),
    checkpoint_every: Optional[float] = typer.Option(None, min=0, help=CKPT_EVERY_HELP),
    checkpoint_dir: Optional[str] = typer.Option(None, help=CKPT_DIR_HELP),
) -> None:
    """Join the queue of a database from any host and train runs until it is empty."""
    from wqe.store.engine import database_url
    from wqe.study.worker import run_pool, work

    _, session_factory = _store(db)
    checkpoints = _checkpoints(db, checkpoint_dir, checkpoint_every)
    ids = [_get_study(session_factory, study).id] if study else None
    processes = _worker_count(processes, oversubscribe)
    try:
        if processes == 1 and not forever:
            n = work(database_url(db), ids, device=device, pack=pack, checkpoints=checkpoints)
            typer.echo(f"queue empty: this worker finished {n} runs")
        elif forever:
            work(database_url(db), ids, forever=True, device=device, pack=pack, checkpoints=checkpoints)
        else:
            run_pool(database_url(db), ids, processes, device=device, pack=pack, checkpoints=checkpoints)
            typer.echo("queue empty")
    except KeyboardInterrupt:
        typer.echo("stopped: the unfinished runs went back to the queue")
        raise typer.Exit(130)


@app.command()
def serve(
    db: Optional[str] = typer.Option(None, "--db", help=DB_HELP),
    host: str = typer.Option("127.0.0.1", help="interface to bind (localhost unless told otherwise)"),
    port: int = typer.Option(8000, min=1, max=65535, help="port"),
) -> None:
    """Serve the dashboard (read-only on the database) at http://HOST:PORT."""
    import uvicorn

    from wqe.store.engine import StoreError, check_schema, make_engine
    from wqe.web.app import create_app

    try:
        check_schema(make_engine(db, read_only=True))
        application = create_app(db)
    except StoreError as err:
        fail(str(err))
    typer.echo(f"wqe dashboard at http://{host}:{port}/ (API docs at /docs)")
    uvicorn.run(application, host=host, port=port, log_level="warning")


def usage_error_line(err: Exception) -> str:
    """A click usage error as one line; an unknown name from a vocabulary says which names exist."""
    import re

    msg = " ".join(err.format_message().split()) if hasattr(err, "format_message") else str(err)
    m = re.match(r"Invalid value for '--([\w-]+)'(?: / '[^']*')?: (?:Value error, )?'(.*)' is not one of (.*?)\.?$", msg)
    if m:
        return f"unknown {m.group(1)} {m.group(2)!r}: choose one of {m.group(3)}"
    return msg


def main() -> None:
    """Entry point of the ``platform`` console command: every usage error is one line and exit code 2."""
    try:  # typer vendors click since 0.2x; older ones use click itself
        from typer._click.exceptions import UsageError
    except ImportError:  # pragma: no cover
        from click.exceptions import UsageError

    try:
        code = app(standalone_mode=False)
    except UsageError as err:
        typer.echo(f"error: {usage_error_line(err)}", err=True)
        sys.exit(2)
    except typer.Exit as err:
        sys.exit(err.exit_code)
    except typer.Abort:
        typer.echo("aborted", err=True)
        sys.exit(1)
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
