"""``capcli report`` and ``capcli report calibrate``: the report of a store's experiment, and what its verdicts
are worth. Thin functions that parse and call, as in ``capcli.cli``."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer

from capcli.cli_parts import DRAWS, _csv_ints, checked_store, choice, stops_cleanly, user_errors
from capcli.errors import UserError

report_app = typer.Typer(invoke_without_command=True)


# --- report ------------------------------------------------------------------------------


@report_app.callback()
@stops_cleanly("no report was written (the --out folder is as it was); run the same command again")
@user_errors
def report(
    ctx: typer.Context,
    store: Path = typer.Option(Path("runs"), "--store", help="Root of the result store."),
    experiment: Optional[str] = typer.Option(
        None, "--experiment", help="Experiment to report (default: the only one, or 'default')."
    ),
    out: Optional[Path] = typer.Option(None, "--out", help="Output folder (default STORE/<experiment>/report)."),
    allow_unfinished: bool = typer.Option(
        False, "--allow-unfinished",
        help="Pool runs that are not done (running, interrupted, failed); REPORT.md lists them at the top."),
    allow_partial: bool = typer.Option(
        False, "--allow-partial",
        help="Pool episode files rewritten by `capcli store repair` or short of episodes; REPORT.md lists them."),
    compare: Optional[str] = typer.Option(
        None, "--compare", metavar="KEY[,KEY...]",
        help="Put the runs' settings of these config keys side by side (e.g. algo.ent_coef,env.variant or arch) "
             "with probabilities of improvement, instead of judging the paper's claims."),
    test_metrics: Optional[str] = typer.Option(
        None, "--test-metrics", metavar="METRIC[,METRIC...]",
        help="With --compare: test only these metrics (e.g. return), so Holm's correction runs over fewer "
             "tests; tables and figures still show every metric."),
    formats: str = typer.Option(
        "png", "--format", metavar="<png|pdf|svg>[,...]",
        help="Files each figure is written as, a comma list: png, pdf, svg (pdf and svg are vector, for papers). "
             "REPORT.md shows the PNG when it is written, else the SVG."),
    dpi: int = typer.Option(100, "--dpi", min=50, max=1200, help="Resolution of the PNG figures, dots per inch."),
) -> None:
    """Tables, figures and a verdict on each of the paper's claims, from the finished runs in the store.

    Refused, with the runs named: a run without a readable config.yaml, a store with no config at all,
    a run that is not done and a repaired or short episode file (the last two unless a flag lets them in).
    `capcli report calibrate` measures what the verdicts are worth (see its --help).
    """
    if ctx.invoked_subcommand is not None:
        return
    import shutil

    from capcli import stopping
    from capcli.report import build_report, figures_base
    from capcli.report.load import resolve_experiment
    from capcli.store import report_folder

    figure_output = figures_base.output(figures_base.parse_formats(formats), dpi)
    checked_store(store)
    if out is not None:
        checked_store(out, "--out")
    name = resolve_experiment(store, experiment)
    target = out if out is not None else store / name / "report"
    if out is None and (link := next((p for p in (target, target.parent) if p.is_symlink()), None)):
        raise UserError(f"{link} is a symbolic link (to {os.readlink(link)}): capcli writes only inside the store "
                        f"{store}; replace it with a real folder, or write the report elsewhere with --out DIR")
    # Built beside the target and swapped in whole: an interrupted, failed or refused report leaves the old
    # one as it was (or none), never a mix; and only a folder that was a report (or empty) is ever replaced.
    report_folder.check_replaceable(target, default=out is None)
    report_folder.remove_stale(target)
    building = report_folder.building_folder(target)
    typer.echo(f"report: {name} of {store}: loading runs and episodes; tables, figures, claims -> {target}", err=True)
    try:
        try:
            from capcli.report.compare import parse_keys

            if test_metrics is not None and compare is None:
                raise UserError("--test-metrics chooses what --compare tests; give --compare KEY too")
            with figure_output:
                build_report(store=store, experiment=experiment, out=building, allow_unfinished=allow_unfinished,
                             allow_partial=allow_partial, compare=parse_keys(compare) if compare is not None else (),
                             test_metrics=parse_keys(test_metrics) if test_metrics is not None else ())
        except Exception:
            if stopping.received():  # an interrupt that a library turned into its own error
                raise stopping.Terminated(stopping.how(), stopping.exit_code()) from None
            raise
        report_folder.write_marker(building, name)
        with stopping.deferred():  # the swap is never cut in half
            report_folder.swap_in(building, target, default=out is None)
    except OSError as err:
        where = err.filename or target
        if str(where).startswith(str(building)):
            where = target / Path(str(where)).relative_to(building) if str(where) != str(building) else target
        import errno

        if out is None and err.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
            raise UserError(f"the store {store} is read-only here (cannot write {where}); write the report "
                            "elsewhere with --out DIR") from None
        raise UserError(f"cannot write the report to {where}: {err.strerror or err}; nothing was left there"
                        + ("" if out is None else " (choose another --out)")) from None
    finally:
        shutil.rmtree(building, ignore_errors=True)  # only ever our own temporary folder
    typer.echo(f"report: {target / 'REPORT.md'}")


@report_app.command("calibrate")
@user_errors
def report_calibrate(
    seeds: str = typer.Option("3", "--seeds", help="Seeds per arch, or a comma list (3,5,10)."),
    trials: int = typer.Option(200, "--trials", min=1, help="Simulated studies per claim and setting."),
    effect: str = typer.Option("null", "--effect", metavar="<null|boundary|paper>,...",
                               help="null, boundary or paper, or a comma list of them."),
    claims: Optional[str] = typer.Option(None, "--claims", help="Only these claims, e.g. C2,C5 (default: all)."),
    summary: Optional[Path] = typer.Option(
        None, "--summary", help="A report's run_scores.csv (or its report folder) whose runs to resample "
        "(default: the converged reproduction's)."
    ),
    draw: str = choice("--draw", DRAWS, default="gaussian", help="gaussian (each arch's run covariance) or resample "
                             "(its runs' residual vectors)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object per claim and setting."),
) -> None:
    """Simulate the claims engine with a known truth and print its false and decided verdict rates."""
    import json

    from capcli.report import calibrate as cal

    results = cal.run_command(_csv_ints(seeds, "--seeds"), trials, effect, claims, summary, draw)
    typer.echo("\n".join(json.dumps(r) for r in cal.as_records(results)) if as_json else cal.render(results))
