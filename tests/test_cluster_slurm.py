"""``hydra/launcher=submitit_slurm`` against a real single-node Slurm (scripts/slurm/start.sh).

Slow: ``pytest -m slow tests/test_cluster_slurm.py`` (as root, with slurm-wlm and munge
installed: ``apt-get install -y slurm-wlm munge``). The fixture starts slurmctld, slurmd and
munged if they are not running and stops what it started.

The timeout test: Slurm's smallest time limit is one minute. submitit asks Slurm for
``--signal=USR2@signal_delay_s``; slurmctld checks time limits every 30 s and sends the
signal at the first check within ``signal_delay_s + 30`` s of the limit, so with a 1-minute
limit and ``signal_delay_s=10`` the job gets USR2 20 to 50 s after it starts (after
submitit installed its handler), requeues itself with ``scontrol requeue`` while its
``max_num_timeout`` lasts, and exits; the requeued job resumes from ``checkpoints/latest.pt``.

The SIGTERM test: preemption and ``scancel`` send SIGTERM well before any limit. ``scancel
--signal=TERM`` delivers it to the job's steps (the training process), which writes latest.pt at its
next update boundary, records the run ``interrupted`` and returns; the sweep ends with exit 143.
The budget has no periodic checkpoint, so the re-run can only resume from the one written on
SIGTERM, and its final weights must equal an uninterrupted twin's.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from capcli.store.runs import RunDir, find_runs

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = REPO / "scripts" / "slurm"

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(shutil.which("slurmctld") is None and not Path("/usr/sbin/slurmctld").exists(),
                       reason="slurm-wlm is not installed (apt-get install -y slurm-wlm munge)"),
    pytest.mark.skipif(os.geteuid() != 0, reason="the single-node Slurm of scripts/slurm/start.sh runs as root"),
]


@pytest.fixture(scope="module")
def slurm_env():
    """Environment for commands that talk to the test cluster; starts it, and stops it after if it started it."""
    env = dict(os.environ)
    env["PATH"] = env.get("PATH", "") + ":/usr/sbin"
    out = subprocess.run(["bash", str(SCRIPTS / "start.sh")], capture_output=True, text=True, env=env, timeout=180)
    assert out.returncode == 0, out.stdout + out.stderr
    lines = out.stdout.strip().splitlines()
    env["SLURM_CONF"] = lines[0].split("=", 1)[1]
    env["HYDRA_FULL_ERROR"] = "1"
    yield env
    if lines[-1] == "started":
        subprocess.run(["bash", str(SCRIPTS / "stop.sh")], env=env, timeout=120)


def _capcli(env, *args, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "capcli", *args], capture_output=True, text=True, env=env,
                          timeout=timeout)


def _popen(env, *args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "capcli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env)


SLURM = ["hydra/launcher=submitit_slurm", "hydra.launcher.cpus_per_task=1"]


def test_two_job_sweep_runs_to_done(slurm_env, tmp_path):
    store = tmp_path / "store"
    started = time.time()
    out = _capcli(slurm_env, "train", "-m", "experiment=smoke", "seed=0,1", *SLURM, "hydra.launcher.timeout_min=5",
                  f"store.root={store}")
    assert out.returncode == 0, out.stdout + out.stderr
    runs = find_runs(store)
    assert [r.seed for r in runs] == [0, 1]
    for run in runs:
        assert run.status == "done" and run.final_checkpoint.is_file()
    # they ran as Slurm jobs: submitit's folders name the Slurm job ids
    assert len(list(store.glob(".hydra/*/.submitit/*/*_log.out"))) == 2
    table = _capcli(slurm_env, "runs", "--store", str(store))
    assert table.returncode == 0 and table.stdout.count("done") == 2, table.stdout
    print(f"2-job Slurm sweep: {time.time() - started:.0f} s")


def _budget(env, tmp_path, seconds: float) -> int:
    """Env steps that take about ``seconds`` of training on this machine now (smoke settings)."""
    store = tmp_path / "calibrate"
    out = _capcli(env, "train", "experiment=smoke", "algo.total_steps=16384", f"store.root={store}")
    assert out.returncode == 0, out.stdout + out.stderr
    (run,) = find_runs(store)
    with open(run.progress_csv) as f:
        speed = float(list(csv.DictReader(f))[-1]["time/sps"])  # steady state, start-up left out
    per_update = 8 * 32 * 16  # smoke's num_envs x num_steps, in blocks of 16 updates
    return int(min(max(speed * seconds // per_update, 16), 512)) * per_update


def test_time_limit_requeue_resumes_to_the_same_weights(slurm_env, tmp_path):
    budget = _budget(slurm_env, tmp_path, seconds=75)  # longer than any one 1-minute job can train
    common = ["experiment=smoke", f"algo.total_steps={budget}", "algo.checkpoint_every=4096"]
    slurm_store, ref_store = tmp_path / "slurm", tmp_path / "ref"
    started = time.time()
    job = _popen(slurm_env, "train", "-m", *common, *SLURM, "hydra.launcher.partition=short",
                 "hydra.launcher.timeout_min=1", "hydra.launcher.signal_delay_s=10",
                 "hydra.launcher.max_num_timeout=12", f"store.root={slurm_store}")
    ref = _popen(slurm_env, "train", *common, f"store.root={ref_store}")  # uninterrupted, in its own process
    try:
        ref_out = ref.communicate(timeout=1200)[0]
        job_out = job.communicate(timeout=1500)[0]
    finally:
        for proc in (job, ref):
            if proc.poll() is None:
                proc.kill()
    assert ref.returncode == 0, ref_out
    assert job.returncode == 0, job_out
    run = RunDir.of(slurm_store, "smoke", "hsn", "ca_cc_gnn", 0)
    assert run.status == "done"
    logs = "\n".join(p.read_text() for p in slurm_store.glob(".hydra/*/.submitit/*/*_log.out"))
    requeues = logs.count("Requeued job")
    assert "this job is timed-out" in logs and requeues >= 1, (
        f"the job finished within its first minute ({budget} steps); raise the budget\n{logs[-2000:]}")
    assert run.read_run_json()["resumed"] is True  # the last incarnation started from latest.pt
    want = torch.load(RunDir.of(ref_store, "smoke", "hsn", "ca_cc_gnn", 0).final_checkpoint,
                      weights_only=True)["actor"]
    got = torch.load(run.final_checkpoint, weights_only=True)["actor"]
    assert want.keys() == got.keys()
    assert all(torch.equal(want[k], got[k]) for k in want)
    table = _capcli(slurm_env, "runs", "--store", str(slurm_store))
    assert table.returncode == 0 and "done" in table.stdout
    print(json.dumps({"budget_steps": budget, "requeues": requeues, "wall_s": round(time.time() - started)}))


def _progress_rows(run: RunDir) -> int:
    try:
        return max(len(run.progress_csv.read_text().splitlines()) - 1, 0)
    except OSError:
        return 0


def test_sigterm_before_the_limit_checkpoints_and_the_rerun_resumes_to_the_same_weights(slurm_env, tmp_path):
    budget = _budget(slurm_env, tmp_path, seconds=40)
    common = ["experiment=smoke", f"algo.total_steps={budget}", f"algo.checkpoint_every={10**9}"]
    slurm_store, ref_store = tmp_path / "slurm", tmp_path / "ref"
    sweep = ["train", "-m", *common, *SLURM, "hydra.launcher.timeout_min=5", f"store.root={slurm_store}"]
    job = _popen(slurm_env, *sweep)
    ref = _popen(slurm_env, "train", *common, f"store.root={ref_store}")
    run = RunDir.of(slurm_store, "smoke", "hsn", "ca_cc_gnn", 0)
    try:
        deadline = time.time() + 300
        while _progress_rows(run) < 2 and time.time() < deadline and job.poll() is None:
            time.sleep(0.2)
        assert _progress_rows(run) >= 2, "the Slurm job never started training"
        queue = subprocess.run(["squeue", "--noheader", "--format=%i"], capture_output=True, text=True,
                               env=slurm_env, timeout=30)
        (job_id,) = queue.stdout.split()
        signalled = subprocess.run(["scancel", "--signal=TERM", job_id], capture_output=True, text=True,
                                   env=slurm_env, timeout=30)
        assert signalled.returncode == 0, signalled.stderr
        job_out = job.communicate(timeout=600)[0]
        ref_out = ref.communicate(timeout=1200)[0]
    finally:
        for proc in (job, ref):
            if proc.poll() is None:
                proc.kill()
    assert ref.returncode == 0, ref_out
    assert job.returncode == 143, job_out
    record = run.read_run_json()
    steps = record["steps"]
    assert record["status"] == "interrupted" and 0 < steps < budget, record
    assert f"{run.name} at step {steps:,}" in job_out and "stopped by SIGTERM" in job_out
    assert torch.load(run.latest_checkpoint, weights_only=True)["counters"]["steps"] == steps
    assert not run.final_checkpoint.exists()
    again = _capcli(slurm_env, *sweep)
    assert again.returncode == 0, again.stdout + again.stderr
    assert run.status == "done" and run.read_run_json()["resumed"] is True
    want = torch.load(RunDir.of(ref_store, "smoke", "hsn", "ca_cc_gnn", 0).final_checkpoint, weights_only=True)
    got = torch.load(run.final_checkpoint, weights_only=True)
    for key in ("actor", "critic"):
        assert want[key].keys() == got[key].keys()
        assert all(torch.equal(want[key][k], got[key][k]) for k in want[key]), key
    print(json.dumps({"budget_steps": budget, "sigterm_at_step": steps}))
