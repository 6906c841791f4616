"""The ``capcli`` command line: one thin function per command that parses and calls.

Heavy imports (torch, pandas, hydra) happen inside commands so ``capcli --help`` stays fast.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer
from typer.core import TyperCommand, TyperOption

from capcli import __version__
from capcli.cli_bench import bench_app
from capcli.cli_parts import (
    CFG_PARTS,
    SCENES,
    _csv_ints,
    checked_store,
    choice,
    command_line,
    device_option,
    option_values,
    plugin_names,
    plugin_versions,
    split_option,
    stops_cleanly,
    user_errors,
)
from capcli.cli_report import report_app
from capcli.errors import UserError

# Typer 0.29 shows every bool option with a type (`--force <bool>`, even `--help <bool>`); a flag takes
# no value, so its help shows the flag alone. A patch of Typer's private method, applied only where a Typer has
# it (any typer>=0.29.3 installs; without the method the help just shows the type).
_display_type = getattr(TyperOption, "display_type_rich", None)
if _display_type is not None:
    def _flag_alone(self, ctx, shown=_display_type):
        return None if getattr(self, "is_flag", False) else shown(self, ctx)

    # (on purpose: the one type: ignore of its kind)
    TyperOption.display_type_rich = _flag_alone  # type: ignore[method-assign]

HELP = {"help_option_names": ["-h", "--help"]}

app = typer.Typer(
    help="Train, evaluate and report heterogeneous multi-robot policies (capability awareness & communication).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    context_settings=HELP,  # inherited by every sub-command and group below
)
store_app = typer.Typer(help="Maintenance of the result store.", no_args_is_help=True)
export_app = typer.Typer(help="The store's runs in other tools (the store stays the source of truth).",
                         no_args_is_help=True)
app.add_typer(bench_app, name="bench")
app.add_typer(store_app, name="store")
app.add_typer(export_app, name="export")
app.add_typer(report_app, name="report")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"capcli {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """capcli: experiment orchestration with a result store."""


# --- train / runs ------------------------------------------------------------------------

# the keys most often set on the command line, shown under `capcli train --help` with their defaults
TRAIN_KEYS = ("seed", "device", "torch_threads", "env.team_size", "env.comm_radius", "env.variant",
              "algo.total_steps", "algo.num_envs", "algo.learning_rate", "arch.hidden", "experiment.name")


def _train_epilog(args: Optional[list[str]] = None) -> str:
    """The config groups with their options (the plugins' too: installed, and those of a ``--config-dir`` given
    before ``--help``), and the most used keys with their defaults (read when shown)."""
    from capcli.orchestration.config import GROUPS, group_options
    from capcli.schema import TrainConfig

    dirs = option_values(args or [], "--config-dir")
    plugin = {"arch": plugin_names("archs", dirs), "env": plugin_names("envs", dirs)}

    def default(key: str) -> str:
        node: object = TrainConfig()
        for part in key.split("."):
            node = getattr(node, part)
        return "null" if node is None else str(node)

    groups = "\n".join(f"  {g}: {', '.join(sorted({*group_options(g, [Path(d) for d in dirs]), *plugin.get(g, [])}))}"
                       for g in GROUPS)
    keys = ", ".join(f"{k}={default(k)}" for k in TRAIN_KEYS)
    return (
        f"[b]Config groups[/b] (capcli's conf/; add your own options with --config-dir DIR):\n{groups}"
        f"\n\n[b]Most used keys[/b] (defaults): {keys}, store.root=runs (or --store)."
        "\n\nLaunchers: hydra/launcher=joblib hydra.launcher.n_jobs=2, submitit_local, submitit_slurm."
        " Search: hydra/sweeper=optuna KEY=interval(LOW,HIGH) hydra.sweeper.n_trials=N (the tune extra; --objective)."
        " Every key and its type: capcli/schema.py; the composed result: --cfg job."
    )


class _TrainCommand(TyperCommand):
    def parse_args(self, ctx, args):
        self.raw_args = list(args)  # what the help reads (--config-dir), before --help stops the parse
        return super().parse_args(ctx, args)

    def format_help(self, ctx, formatter) -> None:
        self.epilog = _train_epilog(getattr(self, "raw_args", []))
        super().format_help(ctx, formatter)


class _EvaluateCommand(_TrainCommand):
    def format_help(self, ctx, formatter) -> None:
        stores = [*option_values(getattr(self, "raw_args", []), "--store"), "runs"]  # the runs' recorded plugins
        names = {"env": plugin_names("envs", stores=stores), "arch": plugin_names("archs", stores=stores)}
        for param in self.params:
            if param.name in names and isinstance(param, TyperOption):
                what = "architecture" if param.name == "arch" else "env"
                param.help = f"Only this {what} ({', '.join(names[param.name])})."
        TyperCommand.format_help(self, ctx, formatter)


def _store_override(overrides: list[str], store: Optional[Path]) -> list[str]:
    """``--store PATH`` as ``store.root=PATH`` (the two may both be given only if they agree)."""
    if store is None:
        return overrides
    given = [o.split("=", 1)[1] for o in overrides if o.lstrip("+").startswith("store.root=")]
    from capcli.orchestration.output_keys import hydra_quoted

    if any(Path(g) != store for g in given):
        raise UserError(f"--store {store} and store.root={given[-1]} disagree; give one of them")
    # quoted: a path is a path to Hydra too, never a sweep (a,b), an interpolation (${...}) or a syntax error
    rest = [o for o in overrides if not o.lstrip("+").startswith("store.root=")]
    return [*rest, f"store.root={hydra_quoted(str(checked_store(store)))}"]


@app.command(context_settings={"allow_extra_args": False}, cls=_TrainCommand)
@user_errors
def train(
    overrides: Optional[list[str]] = typer.Argument(
        None,
        help="Hydra overrides, e.g. env=hsn,hmt arch=ca_mlp,ca_cc_gnn seed=0,1,2 experiment=smoke "
        "hydra/launcher=joblib",
    ),
    multirun: bool = typer.Option(False, "--multirun", "-m",
                                  help="Run every combination (implied by a comma list)."),
    force: bool = typer.Option(False, "--force",
                               help="Retrain runs that are done, failed or corrupt from scratch."),
    extend: bool = typer.Option(False, "--extend",
                                help="Continue runs to a larger algo.total_steps from their last checkpoint."),
    accept_plugin_code: bool = typer.Option(
        False, "--accept-plugin-code",
        help="Keep the results of runs whose plugin's code changed since they trained (refused otherwise)."),
    cfg: Optional[str] = choice("--cfg", CFG_PARTS, default=None,
                                help="Print the composed config (job, hydra or all) and exit."),
    store: Optional[Path] = typer.Option(None, "--store", help="Root of the result store (same as store.root=PATH)."),
    config_dir: Optional[Path] = typer.Option(
        None, "--config-dir",
        help="Your own config folder: experiment/*.yaml (and env/, arch/, algo/ options) beside capcli's.",
    ),
    objective: Optional[str] = typer.Option(
        None, "--objective", metavar="train/METRIC",
        help="What a search (hydra/sweeper=optuna, extra capcli\\[tune]) optimises: the training log's last value "
             "of an episode metric (default train/return).",
    ),
) -> None:
    """Train a sweep of env x architecture x seed into the result store (skips done runs, resumes partial ones)."""
    from capcli import stopping

    try:
        with stopping.raising():  # SIGTERM: jobs checkpoint at their next update boundary, then exit 143
            from capcli import registry
            from capcli.orchestration.sweep import train_command

            registry.load_installed()  # every installed plugin is an option of its group (Hydra's "Available options")

            command = command_line(overrides or [], {"-m": multirun, "--force": force, "--extend": extend,
                                    "--accept-plugin-code": accept_plugin_code, "--store": store,
                                    "--config-dir": config_dir, "--objective": objective})
            if accept_plugin_code:  # read by every job, in this process or a launcher's workers
                from capcli.provenance import ACCEPT_VARIABLE

                os.environ[ACCEPT_VARIABLE] = "1"
            overrides = _store_override(list(overrides or []), store)
            if config_dir is not None:
                from capcli.orchestration.config import user_config_override

                overrides.append(user_config_override(config_dir))
            code = train_command(overrides, multirun=multirun, force=force, cfg_only=cfg, extend=extend,
                                 objective=objective, command=command)
    except KeyboardInterrupt as err:  # one line, no traceback (TrainInterrupted says at which step)
        message = str(err) if str(err) else "interrupted; run the same command again to resume"
        if isinstance(err, stopping.Terminated) and str(err) in ("stopped by SIGTERM", "interrupted"):
            message = f"{err} before training started; run the same command again to resume"
        typer.echo(message, err=True)
        raise typer.Exit(getattr(err, "exit_code", 130)) from None
    if code:
        raise typer.Exit(code)


@app.command()
@user_errors
def runs(store: Path = typer.Option(Path("runs"), "--store", help="Root of the result store."),
         as_json: bool = typer.Option(False, "--json", help="One JSON object per run (for scripts).")) -> None:
    """The store as a table: experiment, env, arch, seed, status, steps, last return, updated (plain columns when
    piped); then the plugin code (version, source digest) its runs were trained with."""
    from capcli.store.listing import print_runs

    print_runs(checked_store(store), as_json=as_json)
    if not as_json and store.is_dir():  # the plugin code the runs were trained with (run.json's "plugins")
        for line in plugin_versions(store):
            typer.echo(line)


# --- evaluate / replay / store -----------------------------------------------------------


@app.command(cls=_EvaluateCommand)
@stops_cleanly("the episode file being written was removed (finished ones are kept); run the same command "
               "again to finish")
@user_errors
def evaluate(
    split: str = split_option(help="One split, a comma list of them, or all (the four, in that order)."),
    store: Path = typer.Option(Path("runs"), "--store", help="Root of the result store."),
    experiment: Optional[str] = typer.Option(None, "--experiment", help="Only this experiment."),
    env: Optional[str] = typer.Option(None, "--env", help="Only this env (its name; --help lists them)."),
    arch: Optional[str] = typer.Option(None, "--arch", help="Only this architecture."),
    sizes: Optional[str] = typer.Option(None, "--sizes", help="Team sizes, e.g. 3,4,5 (large-teams: 8,10,15)."),
    teams: int = typer.Option(100, "--teams", min=1, help="Teams per size."),
    episodes: int = typer.Option(10, "--episodes", min=1, help="Episodes per team."),
    split_seed: int = typer.Option(2023, "--split-seed", help="Seed of the split's teams (same for every run)."),
    stochastic: bool = typer.Option(False, "--stochastic", help="Sample actions instead of greedy."),
    scene: str = choice("--scene", SCENES, default="first",
                        help="Foxglove scene for: first (episode of each team), all, none."),
    steps: str = choice("--steps", SCENES, default="all", help="Per-step /state for: all episodes, first (of each "
                        "team), none. Summaries are always complete; first writes ~10x faster."),
    force: bool = typer.Option(False, "--force", help="Overwrite existing episode files."),
    comm_radius: Optional[str] = typer.Option(
        None, "--comm-radius", help="Evaluate at this communication radius (m, or 'full') instead of each run's own, "
        "into eval/<split>@comm_radius=R.mcap; `report --compare` shows it beside the split."),
    device: str = device_option(help="Where it runs (auto: CUDA where there is one)."),
    jobs: int = typer.Option(1, "--jobs", min=1, help="Runs evaluated at a time, one process each (one per core)."),
    on_env: Optional[str] = typer.Option(
        None, "--on-env", metavar="ENV", help="Evaluate each run on this env instead of its own, when the layouts "
        "are compatible (what the target lacks fixed: docs/extending.md), into eval/<split>@env=ENV.mcap."),
) -> None:
    """Zero-shot evaluation of every finished run on a split's teams, into eval/<split>.mcap."""
    from capcli.evaluation import EvalOptions, evaluate_store
    from capcli.study import SPLITS

    checked_store(store)
    splits = list(SPLITS) if split == "all" else [s.strip() for s in split.split(",") if s.strip()]
    if len(splits) > 1 and sizes:
        raise UserError("--sizes applies to one split (each split has its own sizes); give one --split with it")
    failed = False
    for one in splits:
        options = EvalOptions(
            split=one, store=store, experiment=experiment, env=env, arch=arch,
            sizes=_csv_ints(sizes, "--sizes"), teams=teams, episodes=episodes, split_seed=split_seed,
            stochastic=stochastic, scene=scene, steps=steps, force=force, comm_radius=comm_radius, device=device,
            jobs=jobs, on_env=on_env,
        )
        failed |= evaluate_store(options) != 0
    if failed:
        raise typer.Exit(1)


@app.command()
@user_errors
def replay(
    run_dir: Path = typer.Argument(..., help="A run folder (STORE/<experiment>/<env>/<arch>/seed_<k>)."),
    split: str = typer.Option(..., "--split", metavar="<train|new-teams|new-robots|large-teams>[@VARIANT]",
                              help="Which eval/<split>.mcap to read."),
    episode: int = typer.Option(0, "--episode", help="Episode number in the file (0-based)."),
    out: Path = typer.Option(..., "--out", help="Output image: .png (final frame + trails) or .gif (animation)."),
) -> None:
    """Draw one evaluation episode from its MCAP file."""
    from capcli.replay import replay_episode

    path = replay_episode(checked_store(run_dir, "the run folder"), split=split, episode=episode,
                          out=checked_store(out, "--out"))
    typer.echo(f"wrote {path}")


@store_app.command("repair")
@user_errors
def store_repair(
    file: Path = typer.Argument(..., help="A truncated .mcap episode file."),
    out: Optional[Path] = typer.Option(
        None, "--out", help="Where to write the salvaged file (default: FILE with .repaired.mcap)."
    ),
) -> None:
    """Salvage the complete episodes of a truncated episode file into a new, valid file."""
    from capcli.store.episodes import repair

    report = repair(file, out)
    typer.echo(report)


@store_app.command("upgrade")
@user_errors
def store_upgrade(store: Path = typer.Option(Path("runs"), "--store", help="Root of the result store.")) -> None:
    """Bring a store written by an older capcli to today's format, in place (checksums, config keys added since)."""
    from capcli.store.upgrade import upgrade_store

    typer.echo(upgrade_store(checked_store(store)))


@export_app.command("mlflow")
@user_errors
def export_mlflow(
    store: Path = typer.Option(Path("runs"), "--store", help="Root of the result store."),
    experiment: Optional[str] = typer.Option(None, "--experiment", help="Only this experiment (default: all)."),
    tracking_uri: Optional[str] = typer.Option(
        None, "--tracking-uri",
        help="Any MLflow tracking URI (default: sqlite under each experiment's folder, STORE/<experiment>/mlflow/)."),
    with_episodes: bool = typer.Option(
        False, "--with-episodes",
        help="Copy each run's episode files into its MLflow artifacts (default: linked by a tag)."),
) -> None:
    """Each run as an MLflow run (params: the config; metrics: the training log and the evaluation summaries),
    one MLflow experiment per capcli experiment; re-runnable: unchanged runs are left alone (extra capcli\\[mlflow])."""
    from collections import Counter

    from capcli.report.mlflow_export import default_uri, export_store

    done = export_store(checked_store(store), experiment, tracking_uri, with_episodes)
    for item in done:
        if item.action == "skipped":
            typer.echo(f"skipped {item.run}: {item.note}", err=True)
    counts = Counter(item.action for item in done)
    where = tracking_uri or ", ".join(sorted({default_uri(store, d.run.split('/')[0]) for d in done}))
    typer.echo(f"mlflow: {', '.join(f'{n} {a}' for a, n in sorted(counts.items()))} ({where})")
