"""The command line: thin Typer commands over the library (train, runs, status, tasks, eval, report, experiments,
export, prune, delete). Each command imports what it needs when it runs, so a usage error answers before torch,
gymnasium or a simulator loads."""

from __future__ import annotations

import enum
import shutil
import sys
from pathlib import Path
from typing import Callable, List, Optional

import typer
from rich.console import Console
from typer.core import TyperCommand, TyperGroup, TyperOption

from slackrl import __version__
from slackrl.cli.signals import TERMINATED, Terminated, sigterm_as_interrupt
from slackrl.cli.terminal import labelled
from slackrl.errors import INTERRUPTED, RUNTIME_FAILURE, USAGE_ERROR, ConfigError, SlackrlError
from slackrl.files.artifacts import file_prefix, results_folder

_WIDTH = shutil.get_terminal_size(fallback=(160, 24)).columns  # logs and pipes get wide tables, not wrapped ones
console = Console(width=_WIDTH, markup=False)  # names from the database, a TOML file or a flag print as written
err_console = Console(stderr=True, width=_WIDTH, markup=False)


def fail(message: str, code: int = USAGE_ERROR) -> None:
    """Print a one-line error and exit non-zero."""
    err_console.print(labelled("error:", "bold red", message), highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def _plain_help(params: list) -> list:
    """Choices shown as [a|b|c] and flags with no value (Typer would show <a|b|c> and <bool>)."""
    for param in params:
        if isinstance(param, TyperOption) and param.metavar is None:
            if param.is_flag:
                param.metavar = ""
            elif param.type_descriptor.is_choice:
                param.metavar = "[" + "|".join(str(getattr(c, "value", c)) for c in param.type_descriptor.choices) + "]"
    return params


class Command(TyperCommand):
    """A command whose help reads as people expect (see ``_plain_help``)."""

    def get_params(self, ctx):
        return _plain_help(super().get_params(ctx))


class Group(TyperGroup):
    """The top-level group: that help, and bad flags answered in one line with exit status 2."""

    def get_params(self, ctx):
        return _plain_help(super().get_params(ctx))

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            code = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except typer.TyperException as exc:  # a usage error: unknown flag, bad value, missing option
            where = f" (see '{exc.ctx.command_path} --help')" if getattr(exc, "ctx", None) is not None else ""
            err_console.print(labelled("error:", "bold red", f"{exc.format_message()}{where}"), highlight=False,
                              soft_wrap=True)
            sys.exit(exc.exit_code)
        except typer.Abort:
            err_console.print(labelled("error:", "bold red", "aborted"), highlight=False)
            sys.exit(RUNTIME_FAILURE)
        sys.exit(code if isinstance(code, int) else 0)


app = typer.Typer(
    cls=Group,
    help="slackrl: SAC and slack-variable SAC sweeps, stored in SQLite, tested and reported.",
    no_args_is_help=False,
    add_completion=True,
    pretty_exceptions_enable=False,
)
command = app.command  # every command below passes cls=Command


class Device(str, enum.Enum):
    cpu = "cpu"
    cuda = "cuda"
    auto = "auto"


class Backend(str, enum.Enum):
    local = "local"
    ray = "ray"


class Preset(str, enum.Enum):
    sb3 = "sb3"
    paper = "paper"


class XAxis(str, enum.Enum):
    episodes = "episodes"
    steps = "steps"


class PlotKind(str, enum.Enum):
    box = "box"
    violin = "violin"


class PerturbSquash(str, enum.Enum):
    tanh = "tanh"
    squareplus = "squareplus"


class ExportFormat(str, enum.Enum):
    csv = "csv"
    parquet = "parquet"
    tensorboard = "tensorboard"


DEFAULT_DB = "results/slackrl.db"
DB_OPTION = typer.Option(DEFAULT_DB, "--db", envvar="SLACKRL_DB", help="SQLite results database.")
NETWORK_DB_OPTION = typer.Option(
    False, "--allow-network-db", help="Use a --db on a network filesystem (NFS, SMB, ...) although SQLite's WAL may fail there."
)
CONFIG_OPTION = typer.Option(
    Path("experiments.toml"), "--config", "-c", help="experiments.toml to read (the bundled one when ./experiments.toml is absent)."
)
CONFIG_HASH_OPTION = typer.Option(None, "--config-hash", help="One stored config of the experiment (a hash from `slackrl experiments`, or a prefix of one).")
ALL_CONFIGS_OPTION = typer.Option(False, "--all-configs", help="Every run of the experiment, of every config.")


def _version(value: bool) -> None:
    if value:
        console.print(f"slackrl {__version__}")
        raise typer.Exit()


@app.callback(invoke_without_command=True)
def main(
    ctx: typer.Context,
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
) -> None:
    """Train, test and report SAC vs slack-SAC over seed × task × method sweeps."""
    if ctx.invoked_subcommand is None:
        console.print(ctx.get_help())


def guarded(fn: Callable[[], int | None]) -> None:
    """Run a command body, turning every error into a one-line message and its exit status (2 usage, 1 runtime;
    130 after Ctrl-C, 143 after SIGTERM, which stops it the same way)."""
    try:
        with sigterm_as_interrupt() as sigterm:
            code = fn()
        if code == INTERRUPTED and sigterm.received:
            code = TERMINATED
    except SlackrlError as exc:
        fail(str(exc), exc.exit_code)
    except OSError as exc:
        fail(f"{exc.strerror or exc}{': ' + str(exc.filename) if exc.filename else ''}", RUNTIME_FAILURE)
    except Terminated:
        fail("terminated (SIGTERM)", TERMINATED)
    except KeyboardInterrupt:
        fail("interrupted", INTERRUPTED)
    except Exception as exc:
        from slackrl.store.source import DatabaseError  # imported only now: a usage error need not load the store

        if not isinstance(exc, DatabaseError):
            raise
        fail(f"database error: {exc}", RUNTIME_FAILURE)  # what the store did not anticipate: one line, non-zero
    if code:
        raise typer.Exit(code)


def experiments_file(path: Path) -> Path:
    """:func:`slackrl.experiments.experiments_file`, imported when a command needs it (usage errors stay fast)."""
    from slackrl.experiments import experiments_file as resolve

    return resolve(path)


def definition_of(config: Path, name: str):
    """``name`` as experiments.toml defines it now (a ``Definition``), or None when the file does not define it."""
    from slackrl.experiments import find_experiment

    experiment = find_experiment(experiments_file(config), name)
    if experiment is None:
        return None
    return definition(experiment)


def definition(experiment):
    """What the store compares with an experiment's stored configs (its tasks' revisions looked up)."""
    from slackrl.store.selection import Definition
    from slackrl.train.envs import task_conditions, task_revision

    experiment = experiment.with_task_facts(task_revision, task_conditions)
    return Definition(experiment.resolved(), experiment.config_hash, experiment.run_keys())


def selection_for(db: str, experiment: Optional[str], config: Path, config_hash: Optional[str], all_configs: bool):
    """(experiment name, Selection): the runs a report or an export shows."""
    from slackrl.report.data import resolve_experiment
    from slackrl.store.selection import Selection

    name = resolve_experiment(db, experiment)
    if config_hash is not None or all_configs:
        return name, Selection(config_hash, all_configs)
    return name, Selection(definition=definition_of(config, name))


@command(cls=Command)
def train(
    experiment: Optional[str] = typer.Option(None, "--experiment", "-e", help="Experiment to run (from --config), or the name of an ad-hoc one."),
    config: Path = CONFIG_OPTION,
    task: List[str] = typer.Option([], "--task", "-t", help="Ad hoc: a task id or alias (repeatable)."),
    method: List[str] = typer.Option([], "--method", "-m", help="Ad hoc: 'sac' or 'slack' (repeatable; default both)."),
    seed: List[int] = typer.Option([], "--seed", "-s", help="Ad hoc: a seed (repeatable; default 0)."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Budget per run in env steps."),
    episodes: Optional[int] = typer.Option(None, "--episodes", help="Budget per run in episodes."),
    set_: List[str] = typer.Option([], "--set", help="Override a config field, KEY=VALUE (repeatable), e.g. learning_starts=1000."),
    preset: Optional[Preset] = typer.Option(None, "--preset", help="Defaults to start from."),
    db: str = DB_OPTION,
    device: Device = typer.Option(Device.auto, "--device", help="Where to train."),
    backend: Backend = typer.Option(Backend.local, "--backend", help="local (process pool) or ray."),
    workers: Optional[int] = typer.Option(None, "--workers", "-w", help="Worker processes (default: cores on CPU, GPUs on CUDA)."),
    group_size: Optional[int] = typer.Option(None, "--group-size", "-g", help="Members per batched group (default 6 on CPU, 24 on GPU)."),
    threads: Optional[int] = typer.Option(None, "--threads", help="torch threads per worker (default: the CPUs this process may use — affinity mask, cgroup quota, Slurm — shared among the workers)."),
    address: Optional[str] = typer.Option(None, "--address", help="Ray cluster address ('auto' or host:port); none starts a local Ray."),
    storage: Optional[str] = typer.Option(None, "--storage", help="Folder for checkpoints and the compile cache, one every node mounts on a cluster (default: the database's folder)."),
    allow_network_db: bool = NETWORK_DB_OPTION,
    keep_checkpoints: bool = typer.Option(False, "--keep-checkpoints", help="Keep each finished run's checkpoint of its final state (critics, optimisers, replay buffer)."),
    retry_failed: bool = typer.Option(False, "--retry-failed", help="Train failed runs again (from their checkpoint if it exists)."),
    tensorboard: Optional[Path] = typer.Option(None, "--tensorboard", help="Also write TensorBoard event files here as episodes arrive, one folder per run."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Train an experiment's runs (default: the 'demo' experiment), skipping finished ones."""

    def body() -> int:
        from slackrl.experiments import select_experiment
        from slackrl.train.runtime import prefer_passive_waits

        prefer_passive_waits()  # before torch loads (the scheduler's import below loads it)
        if task:  # the task first: a wrong name is the likeliest mistake, and needs no torch to find
            from slackrl.train.envs import check_task

            for name in task:
                check_task(name)
        from slackrl.config import parse_set_option

        for option in set_:  # a bad --set is a usage error before experiments.toml is read
            parse_set_option(option)
        chosen = select_experiment(
            experiments_file(config), experiment, task, method, seed, steps, episodes, set_, preset.value if preset else None
        )
        from slackrl.cli.progress import SweepProgress
        from slackrl.sweep.scheduler import SweepOptions, run_experiment  # torch and gymnasium load here

        options = SweepOptions(backend.value, workers, group_size, device.value, address, results_dir=str(results_folder(db)),
                               keep_checkpoints=keep_checkpoints, retry_failed=retry_failed,
                               file_prefix=file_prefix(db), storage=storage,
                               allow_network_db=allow_network_db, threads=threads)
        live = None
        if tensorboard is not None:
            from slackrl.export.tensorboard import LiveTensorBoard

            live = LiveTensorBoard(tensorboard)
        with SweepProgress(console, enabled=not quiet) as progress:
            def on_plan(rows) -> None:
                progress.plan(rows)
                if live:
                    live.plan(rows)

            def on_records(records) -> None:
                progress.update(records)
                if live:
                    live.update(records)

            try:
                summary = run_experiment(chosen, db, options, on_records=on_records, on_plan=on_plan,
                                         on_layout=lambda line: console.print(line, highlight=False))
            finally:
                if live:
                    live.close()
        return progress.print_summary(summary)

    guarded(body)


@command(cls=Command)
def runs(
    experiment: Optional[str] = typer.Option(None, "--experiment", "-e", help="Only this experiment."),
    db: str = DB_OPTION,
) -> None:
    """List runs with their status, episodes done and latest return."""
    from slackrl.cli.status import runs_table

    guarded(lambda: console.print(runs_table(db, experiment)))


@command(cls=Command)
def status(
    experiment: Optional[str] = typer.Option(None, "--experiment", "-e", help="Only this experiment."),
    db: str = DB_OPTION,
) -> None:
    """Pending / running / finished / failed runs per experiment, progress and an ETA."""
    from slackrl.cli.status import status_tables

    def body() -> None:
        for table in status_tables(db, experiment):
            console.print(table)

    guarded(body)


@command("experiments", cls=Command)
def experiments_(
    config: Path = CONFIG_OPTION,
    db: str = DB_OPTION,
) -> None:
    """The experiments of experiments.toml and of the database: configs, runs shown and superseded, status counts."""
    from slackrl.cli.status import experiments_table
    from slackrl.experiments import load_experiments

    def body() -> None:
        defined = load_experiments(experiments_file(config))
        definitions = {n: definition(e) for n, e in defined.items()}
        descriptions = {n: e.description for n, e in defined.items()}
        console.print(experiments_table(db, definitions, descriptions, str(experiments_file(config))))

    guarded(body)


@command(cls=Command)
def tasks(
    names: Optional[List[str]] = typer.Argument(None, help="Only these tasks (gymnasium ids or the paper's aliases)."),
    config: Path = CONFIG_OPTION,
) -> None:
    """The tasks slackrl knows: gymnasium id, the paper's aliases, action space, |A|, simulator, what each needs.

    Without names: the aliases' tasks and every task experiments.toml names (each built once to read its spaces)."""

    def body() -> None:
        from slackrl.cli.catalogue import describe, known_task_ids, tasks_table
        from slackrl.train.envs import check_task

        if names:
            for name in names:
                check_task(name)
            chosen = list(dict.fromkeys(names))
        else:
            from slackrl.experiments import load_experiments

            chosen = known_task_ids(t for e in load_experiments(experiments_file(config)).values() for t in e.tasks)
        console.print(tasks_table(describe(t) for t in chosen))

    guarded(body)


@command("eval", cls=Command)
def eval_(
    experiment: Optional[str] = typer.Option(None, "--experiment", "-e", help="Only this experiment's runs (with --import-sb3: the experiment to add the model to)."),
    test_episodes: Optional[int] = typer.Option(None, "--test-episodes", "--episodes", "-n", help="Test episodes per run (default: the experiment's test_episodes)."),
    perturb: bool = typer.Option(False, "--perturb", help="Also run the perturbed tests (p and amplitude per task)."),
    perturb_squash: Optional[PerturbSquash] = typer.Option(
        None, "--perturb-squash", help="Map of the perturbation noise, Box tasks only (default: the experiment's"
        " perturb_squash, else each run's own squash)."),
    db: str = DB_OPTION,
    backend: Backend = typer.Option(Backend.local, "--backend", help="local (process pool) or ray."),
    workers: Optional[int] = typer.Option(None, "--workers", "-w", help="Worker processes (default: cores)."),
    address: Optional[str] = typer.Option(None, "--address", help="Ray cluster address."),
    run_id: Optional[int] = typer.Option(None, "--run", help="Only this run (see `slackrl runs`)."),
    render: Optional[Path] = typer.Option(None, "--render", help="With --run: write one deterministic episode to this .mp4 or .gif."),
    import_sb3: Optional[Path] = typer.Option(None, "--import-sb3", help="Store a Stable-Baselines3 SAC model (.zip) as a run of method sb3-sac and test it (deterministic and perturbed); needs --task and --seed."),
    task: Optional[str] = typer.Option(None, "--task", "-t", help="With --import-sb3: the task the model was trained on."),
    seed: Optional[int] = typer.Option(None, "--seed", "-s", help="With --import-sb3: its seed (the run's seed, which seeds its tests)."),
    allow_network_db: bool = NETWORK_DB_OPTION,
) -> None:
    """Test every finished run that lacks tests: deterministic actions, perturbed ones with --perturb, and each test
    condition its task lists in experiments.toml (a baseline condition once per seed, as method 'fixed')."""
    from slackrl.cli.progress import interrupted_or_failed_status
    from slackrl.evaluation import driver

    def body() -> int:
        n = test_episodes
        if render is not None:
            return _render(db, run_id, render)
        if import_sb3 is not None:
            if task is None or seed is None:
                raise ConfigError("--import-sb3 needs --task TASK and --seed SEED")
            new_run, summary = driver.import_sb3(db, import_sb3, task, seed, experiment, n, workers or 1)
            console.print(f"run {new_run} (sb3-sac, {task}, seed {seed}):", end=" ", highlight=False)
        elif task is not None or seed is not None:
            raise ConfigError("--task and --seed go with --import-sb3")
        else:
            summary = driver.run_eval(db, experiment, n, perturb, backend.value, workers, "cpu", address, run_id,
                                       perturb_squash.value if perturb_squash else None, allow_network_db)
        for note in summary.notes:
            err_console.print(labelled("note:", "yellow", note), highlight=False)
        console.print(f"tested {len(summary.tested)} test sets · skipped {summary.skipped} already done", highlight=False)
        for rid, error in summary.errors.items():
            err_console.print(labelled(f"run {rid}:", "red", error), highlight=False)
        if summary.interrupted:
            err_console.print(labelled("interrupted:", "yellow", "rerun to finish the remaining tests"))
        return interrupted_or_failed_status(summary.interrupted, bool(summary.errors))

    guarded(body)


@command(cls=Command)
def report(
    experiment: Optional[str] = typer.Option(None, "--experiment", "-e", help="Experiment to report (default: the only one in the database)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output folder.", show_default="<db folder>/<db name>-<experiment>/report"),
    db: str = DB_OPTION,
    config: Path = CONFIG_OPTION,
    config_hash: Optional[str] = CONFIG_HASH_OPTION,
    all_configs: bool = ALL_CONFIGS_OPTION,
    x: Optional[XAxis] = typer.Option(None, "--x", help="x axis of the learning curves.", show_default="the experiment's budget unit"),
    formats: str = typer.Option("png", "--format", help="Figure formats, comma-separated: png,pdf,svg."),
    smooth: int = typer.Option(1, "--smooth", help="Trailing moving-average window of the curves in episodes (1 = none)."),
    kind: PlotKind = typer.Option(PlotKind.box, "--kind", help="Test figures as box or violin plots."),
    tests: Optional[int] = typer.Option(None, "--tests", help="Show the tests of this many episodes (default: the"
                                        " experiment's test_episodes); other test sets are left out and named."),
) -> None:
    """Figures 1–6, statistics (CSV, Markdown) and a self-contained report.html for one experiment.

    Runs shown: those of the config experiments.toml defines now, else of the config most recently trained."""

    def body() -> None:
        from slackrl.report import build_report, parse_formats

        name, selection = selection_for(db, experiment, config, config_hash, all_configs)
        from slackrl.algo.temperature import delta_loss_curves  # torch: once the experiment is known
        result = build_report(db, name, out_dir=out, x=x.value if x else None, formats=parse_formats(formats),
                              smooth=smooth, kind=kind.value, selection=selection,
                              delta_loss_curves=delta_loss_curves(), test_episodes=tests)
        console.print(f"wrote {len(result.paths)} files to {result.out_dir}; open {result.html}", highlight=False)
        if result.tests:
            console.print(f"tests shown: {result.tests}", highlight=False)
        for note in result.left_out_tests:
            console.print(f"note: {note}", highlight=False)
        if result.superseded:
            console.print(f"note: {result.superseded}", highlight=False)
        for note in result.missing:
            console.print(f"  missing: {note}", highlight=False)

    guarded(body)


@command(cls=Command)
def reproduce(
    experiment: str = typer.Option("paper-tiny", "--experiment", "-e", help="Experiment to measure the paper's claims on."),
    out: Path = typer.Option(Path("REPRODUCTION.md"), "--out", help="The page to write."),
    docs: Path = typer.Option(Path("docs"), "--docs", help="Folder for the page's figures (docs/reproduction-*.png)."),
    data_dir: Optional[Path] = typer.Option(None, "--data", help="Folder for the shipped data (runs, episodes, tests as CSV).", show_default="<docs>/reproduction"),
    db: str = typer.Option("results/paper-tiny.db", "--db", help="Results database."),
    config: Path = CONFIG_OPTION,
    cores: Optional[int] = typer.Option(None, "--cores", min=1, help="Cores the experiment trained on.", show_default="this machine's"),
) -> None:
    """Write REPRODUCTION.md: the paper's claims measured on one experiment, judged on one scale, with its figures,
    the data it was measured on and how long the full studies take."""

    def body() -> None:
        from slackrl.algo.temperature import delta_loss_curves
        from slackrl.report.reproduction import write_reproduction

        path = write_reproduction(db, experiment, out, docs, experiments_file(config), cores,
                                  data_dir=data_dir, delta_loss_curves=delta_loss_curves())
        console.print(f"wrote {path}", highlight=False)

    guarded(body)


@command(cls=Command)
def export(
    experiment: Optional[str] = typer.Option(None, "--experiment", "-e", help="Experiment to export (default: the only one in the database)."),
    format_: ExportFormat = typer.Option(ExportFormat.csv, "--format", help="runs/episodes/tests tables as CSV or Parquet, or TensorBoard event files (one folder per run)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output folder.", show_default="<db folder>/<db name>-<experiment>/export/<format>"),
    db: str = DB_OPTION,
    config: Path = CONFIG_OPTION,
    config_hash: Optional[str] = CONFIG_HASH_OPTION,
    all_configs: bool = ALL_CONFIGS_OPTION,
) -> None:
    """Export the runs a report shows (or --all-configs) for pandas, Arrow or TensorBoard."""
    from slackrl.export import default_export_dir
    from slackrl.export import export as export_experiment

    def body() -> None:
        name, selection = selection_for(db, experiment, config, config_hash, all_configs)
        folder = out if out is not None else default_export_dir(db, name, format_.value)
        written = export_experiment(db, name, format_.value, folder, selection)
        what = "run folders" if format_ is ExportFormat.tensorboard else "files"
        console.print(f"wrote {len(written)} {what} to {folder}", highlight=False)

    guarded(body)


def _print_plan(plan, done: bool, dry_run: bool = False) -> None:
    verb = "deleted" if done else "would delete" if dry_run else "about to delete"
    console.print(f"{verb} {plan.summary()}" + (" (a dry run: pass --yes to delete them)" if dry_run and not plan.empty else ""),
                  highlight=False)
    for run in plan.runs:
        console.print(f"  run {run.run_id}  {run.experiment}  {run.task} {run.method} seed {run.seed}  {run.status}"
                      f"  ({run.reason})", highlight=False)
    for cfg in plan.configs:
        console.print(f"  config {cfg.config_hash} of {cfg.experiment} ({cfg.runs} runs)", highlight=False)
    for path, why in plan.files:
        console.print(f"  file {path}  ({why})", highlight=False)
    for note in plan.notes:
        console.print(f"  kept: {note}", highlight=False)


@command(cls=Command)
def prune(
    experiment: Optional[str] = typer.Option(None, "--experiment", "-e", help="Only this experiment's runs and configs (orphaned files: always all)."),
    yes: bool = typer.Option(False, "--yes", "-y", help="Delete (without it: a dry run that lists what would go)."),
    keep_failed: bool = typer.Option(False, "--keep-failed", help="Keep failed runs."),
    config: Path = CONFIG_OPTION,
    db: str = DB_OPTION,
) -> None:
    """Delete superseded configs and their runs, failed runs, orphaned policy and checkpoint files.

    Without --yes, a dry run that lists what would go. Current: the config experiments.toml defines now, else the one most recently trained.

    Rows go in one transaction, files after it."""
    from slackrl.experiments import load_experiments
    from slackrl.store import connect, open_existing
    from slackrl.store.prune import execute, plan_prune

    def body() -> None:
        open_existing(db).close()  # a missing database is an error, not a new empty one
        defined = load_experiments(experiments_file(config))
        definitions = {n: definition(e) for n, e in defined.items()}

        def make(conn):
            return plan_prune(conn, definitions, str(results_folder(db)), file_prefix(db), experiment,
                              failed=not keep_failed)

        if not yes:
            _print_plan(make(db), done=False, dry_run=True)
            return
        conn = connect(db)
        try:
            _print_plan(execute(conn, make), done=True)
        finally:
            conn.close()

    guarded(body)


@command(cls=Command)
def delete(
    run_id: List[int] = typer.Option(..., "--run", help="A run to delete, with its episodes, tests and files (repeatable)."),
    yes: bool = typer.Option(False, "--yes", "-y", help="Do not ask for confirmation."),
    db: str = DB_OPTION,
) -> None:
    """Delete runs by id (see `slackrl runs`)."""
    from slackrl.store import connect, open_existing
    from slackrl.store.prune import execute, plan_delete

    def body() -> int:
        open_existing(db).close()

        def make(conn):
            return plan_delete(conn, run_id, str(results_folder(db)), file_prefix(db))

        if not yes:
            _print_plan(make(db), done=False)
            if not typer.confirm("delete them?", default=False):
                err_console.print("nothing deleted")
                return RUNTIME_FAILURE
        conn = connect(db)
        try:
            _print_plan(execute(conn, make), done=True)
        finally:
            conn.close()
        return 0

    guarded(body)


def _render(db: str, run_id: Optional[int], out: Path) -> int:
    from slackrl.conditions import BASELINE_METHOD
    from slackrl.evaluation.render import render_policy
    from slackrl.store import results

    if run_id is None:
        raise ConfigError("--render needs --run RUN_ID")
    runs_ = results.runs(db)
    row = runs_[runs_.run_id == run_id]
    if row.empty:
        raise ConfigError(f"unknown run {run_id} in {db} (see `slackrl runs`)")
    run = row.iloc[0]
    if run.method == BASELINE_METHOD:  # a baseline has no policy: its neutral action is rendered
        frames = render_policy(None, int(run.seed), out, task=run.task)
    elif run.status != "finished" or not run.policy_path or run.origin != "trained":
        raise ConfigError(f"run {run_id} is {run.status}: only finished slackrl runs have a policy to render")
    else:
        frames = render_policy(run.policy_path, int(run.seed), out)
    console.print(f"wrote {out} ({frames} frames)")
    return 0

