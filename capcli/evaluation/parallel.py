"""``capcli evaluate --jobs N``: runs evaluated N at a time, one worker process each (issue 21 §2).

One evaluation is a batched rollout on one core (``EvalOptions.threads``), so a study's evaluation on a machine
with free cores is as many times faster as it has workers. Workers are spawned (never forked: a forked torch
thread pool can hang) and take one run at a time, each first registering the plugins its run.json records (a
file plugin beside a ``--config-dir``, which a spawned process has not loaded); each run's file is written and
locked exactly as in one process. Ctrl-C reaches every worker through the terminal; a SIGTERM to
``capcli evaluate`` alone is handed on to them. Either way each worker removes the file it was writing
(``EpisodeWriter``), finished files stay, and the command ends as one process would: one line and exit 130 or 143.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from capcli import stopping
from capcli.console import stderr_console
from capcli.evaluation.options import EvalOptions, Outcome

EvaluateOne = Callable[..., Outcome]
"""``command.evaluate_one``, passed in (a module-level function pickles by name): parallel stays below command."""


def _worker(evaluate_one: EvaluateOne, run_path: str, options: EvalOptions, sizes: list[int],
            teams: dict[int, Any]) -> tuple[Outcome, list[tuple[int, float]]]:
    """One run, in a worker: its outcome and each size's mean return (for the parent's progress)."""
    import torch

    from capcli import registry
    from capcli.errors import UserError
    from capcli.store.runs import RunDir

    # The parent stops a worker with SIGINT (``_interrupt_workers``). A capcli started in the background of a
    # script (`capcli evaluate ... &`, nohup) inherits SIGINT ignored, and so would every worker: they would
    # finish their files after the stop. KeyboardInterrupt again, whatever was inherited.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    torch.set_num_threads(max(1, options.threads))
    console = stderr_console()
    means: list[tuple[int, float]] = []
    run = RunDir(Path(run_path))
    try:  # a spawned worker has not seen the plugins the parent registered: a file beside a --config-dir
        registry.load_recorded(run.read_run_json())
    except UserError:
        pass  # an unreadable run.json: evaluate_one names it
    outcome = evaluate_one(run, options, sizes, teams, lambda size, m: means.append((size, m)),
                           lambda text: console.print(f"[evaluate] {text}", highlight=False, markup=False))
    return outcome, means


def evaluate_in_workers(evaluate_one: EvaluateOne, todo: Sequence[Any], options: EvalOptions, sizes: list[int],
                        teams_by_env: dict[str, dict[int, Any]], advance: Callable[[str], None]) -> list[Outcome]:
    """Every run of ``todo`` on ``options.jobs`` workers; their outcomes, in the order they finished."""
    outcomes: list[Outcome] = []
    executor = ProcessPoolExecutor(max_workers=min(options.jobs, len(todo)), mp_context=get_context("spawn"))
    pending: dict[Future, Any] = {}
    try:
        for run in todo:
            pending[executor.submit(_worker, evaluate_one, str(run.path), options, sizes, teams_by_env[run.env])] = run
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                run = pending.pop(future)
                outcome, means = future.result()
                for size, mean in means:
                    advance(f"{run.name} size {size}: mean return {mean:.3f}")
                outcomes.append(outcome)
    except BaseException:
        for future in pending:
            future.cancel()
        _interrupt_workers(executor)
        executor.shutdown(wait=True, cancel_futures=True)
        if stopping.received():
            raise stopping.Terminated(stopping.how(), stopping.exit_code()) from None
        raise
    executor.shutdown(wait=True)
    return outcomes


def _interrupt_workers(executor: ProcessPoolExecutor) -> None:
    """SIGINT to each live worker, so that it unwinds (and removes its partial file) instead of being killed."""
    for process in list(getattr(executor, "_processes", {}).values()):
        if process.is_alive() and process.pid is not None:
            try:
                os.kill(process.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
