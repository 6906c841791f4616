"""Sweeps on a real local Ray cluster (``ray start --head``), joined with ``address=auto``.

Slow: ``pytest -m slow tests/test_cluster_ray.py`` (needs ``pip install 'capcli[ray]'``). The
fixture starts a head node of its own (``ray start --head --block`` on a free port, token
authentication on, with a token in a temporary file) and stops exactly that process group after.

* ``hydra/launcher=capcli_ray``: capcli's launcher (each job a Ray task).
* ``hydra/launcher=ray``: the published hydra-ray-launcher, when it is importable (its
  ``cloudpickle<3`` pin keeps it out of capcli's extra; to try it, install it into a folder,
  ``pip install --no-deps --target DIR hydra-ray-launcher==1.2.2 cloudpickle==2.2.1``, and set
  ``CAPCLI_HYDRA_RAY_LAUNCHER_PATH=DIR``). It needs ``+hydra.launcher.ray.init.object_store_memory=null``
  (docs/cluster.md says why).
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
from importlib.util import find_spec
from pathlib import Path

import pytest

from capcli.store.runs import find_runs

REPO = Path(__file__).resolve().parents[1]
EXTRA_PATH = os.environ.get("CAPCLI_HYDRA_RAY_LAUNCHER_PATH", "")

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(find_spec("ray") is None, reason="ray is not installed (pip install 'capcli[ray]')"),
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ray_cli() -> str:
    here = Path(sys.executable).with_name("ray")
    return str(here) if here.exists() else (shutil.which("ray") or "ray")


@pytest.fixture(scope="module")
def ray_env(tmp_path_factory):
    """Environment for commands that join the fixture's Ray head with address=auto."""
    tmp = tmp_path_factory.mktemp("ray")
    token = tmp / "auth_token"
    token.write_text(secrets.token_hex(32) + "\n")
    token.chmod(0o600)
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    # hydra_plugins/capcli_ray_launcher from the source tree (a wheel ships it), and the published
    # launcher's folder if one was given; the head passes it on to its workers
    env["PYTHONPATH"] = os.pathsep.join(p for p in (EXTRA_PATH, str(REPO), env.get("PYTHONPATH", "")) if p)
    env.update(RAY_AUTH_TOKEN_PATH=str(token), RAY_USAGE_STATS_ENABLED="0", HYDRA_FULL_ERROR="1")
    log = tmp / "head.log"
    with open(log, "w") as out:
        head = subprocess.Popen(
            [_ray_cli(), "start", "--head", "--block", f"--port={_free_port()}", "--num-cpus=2",
             "--include-dashboard=false", "--disable-usage-stats"],
            stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    try:
        deadline = time.time() + 180
        while "block forever" not in log.read_text():
            assert head.poll() is None, log.read_text()
            assert time.time() < deadline, "ray start --head did not come up:\n" + log.read_text()
            time.sleep(0.5)
        yield env
    finally:
        head.send_signal(signal.SIGTERM)  # --block: stops the processes it started
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait()


def _sweep(env, store, *launcher):
    started = time.time()
    proc = subprocess.Popen([sys.executable, "-m", "capcli", "train", "-m", "experiment=smoke", "seed=0,1",
                             *launcher, f"store.root={store}"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    out = proc.communicate(timeout=600)[0]
    assert proc.returncode == 0, out
    runs = find_runs(store)
    assert [r.seed for r in runs] == [0, 1]
    for run in runs:
        assert run.status == "done" and run.final_checkpoint.is_file()
        assert run.read_run_json()["pid"] != proc.pid  # trained in a Ray worker, not in capcli
    table = subprocess.run([sys.executable, "-m", "capcli", "runs", "--store", str(store)], capture_output=True,
                           text=True, env=env, timeout=120)
    assert table.returncode == 0 and table.stdout.count("done") == 2, table.stdout
    print(f"{launcher[0]}: 2-job sweep {time.time() - started:.0f} s")


def test_capcli_ray_launcher_two_job_sweep(ray_env, tmp_path):
    _sweep(ray_env, tmp_path / "store", "hydra/launcher=capcli_ray", "hydra.launcher.address=auto")


def test_published_hydra_ray_launcher_two_job_sweep(ray_env, tmp_path):
    probe = subprocess.run([sys.executable, "-c", "import hydra_plugins.hydra_ray_launcher"], env=ray_env,
                           capture_output=True, timeout=60)
    if probe.returncode != 0:
        pytest.skip("hydra-ray-launcher is not installed (see this module's docstring)")
    _sweep(ray_env, tmp_path / "store", "hydra/launcher=ray", "hydra.launcher.ray.init.address=auto",
           "+hydra.launcher.ray.init.object_store_memory=null")
