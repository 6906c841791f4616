"""capcli.launchers.checks: one message when Slurm or Ray is asked for but missing or unreachable."""

from __future__ import annotations

import os
import socket
import stat

import pytest

from capcli.errors import UserError
from capcli.launchers import checks
from capcli.launchers.checks import check_launcher, requested_launcher, resolve_ray_address


def test_requested_launcher():
    assert requested_launcher(["seed=0,1"]) is None
    assert requested_launcher(["hydra/launcher=joblib", "hydra/launcher=submitit_slurm"]) == "submitit_slurm"
    assert requested_launcher(["+hydra/launcher=capcli_ray"]) == "capcli_ray"


@pytest.mark.parametrize("launcher", [None, "basic", "joblib", "submitit_local"])
def test_local_launchers_need_nothing(launcher):
    check_launcher([f"hydra/launcher={launcher}"] if launcher else [], env={"PATH": ""})


def _fake_tool(folder, name, body):
    path = folder / name
    path.write_text(f"#!/bin/sh\n{body}\n")
    path.chmod(path.stat().st_mode | stat.S_IXUSR)


def test_slurm_not_installed(tmp_path):
    with pytest.raises(UserError) as err:
        check_launcher(["hydra/launcher=submitit_slurm"], env={"PATH": str(tmp_path)})
    message = str(err.value)
    assert "sbatch, squeue, scontrol is not on PATH" in message
    assert "apt-get install slurm-wlm munge" in message and "scripts/slurm/start.sh" in message


def test_slurm_controller_down(tmp_path):
    for tool in ("sbatch", "squeue"):
        _fake_tool(tmp_path, tool, "exit 0")
    _fake_tool(tmp_path, "scontrol", 'echo "Slurmctld(primary) at vm is DOWN"; exit 1')
    env = {"PATH": f"{tmp_path}:/bin:/usr/bin", "SLURM_CONF": "/nowhere/slurm.conf"}
    with pytest.raises(UserError) as err:
        check_launcher(["hydra/launcher=submitit_slurm"], env=env)
    message = str(err.value)
    assert "does not answer (Slurmctld(primary) at vm is DOWN" in message
    assert "/nowhere/slurm.conf" in message and "scripts/slurm/start.sh" in message


def test_slurm_controller_up(tmp_path):
    for tool in ("sbatch", "squeue"):
        _fake_tool(tmp_path, tool, "exit 0")
    _fake_tool(tmp_path, "scontrol", 'echo "Slurmctld(primary) at vm is UP"')
    check_launcher(["hydra/launcher=submitit_slurm"], env={"PATH": f"{tmp_path}:/bin:/usr/bin"})


def test_ray_not_installed(monkeypatch):
    real = checks.find_spec
    monkeypatch.setattr(checks, "find_spec", lambda name: None if name == "ray" else real(name))
    for launcher in ("ray", "capcli_ray"):
        with pytest.raises(UserError, match=r"needs Ray: pip install 'capcli\[ray\]'.*ray start --head"):
            check_launcher([f"hydra/launcher={launcher}"], env={})


def test_ray_plugin_missing(monkeypatch):
    monkeypatch.setattr(checks, "find_spec", lambda name: object() if name == "ray" else None)
    with pytest.raises(UserError, match="pip install hydra-ray-launcher"):
        check_launcher(["hydra/launcher=ray"], env={})


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ray_cluster_not_running(monkeypatch, tmp_path):
    monkeypatch.setattr(checks, "find_spec", lambda name: object())
    env = {"RAY_TMPDIR": str(tmp_path)}  # no ray_current_cluster there: nothing was started
    with pytest.raises(UserError, match=r"no running Ray cluster was found.*ray start --head"):
        check_launcher(["hydra/launcher=capcli_ray"], env=env)  # address defaults to auto
    port = _closed_port()
    with pytest.raises(UserError, match=rf"Ray cluster at 127.0.0.1:{port} does not answer.*ray start --head"):
        check_launcher(["hydra/launcher=ray", f"hydra.launcher.ray.init.address=127.0.0.1:{port}"], env=env)
    (tmp_path / "ray").mkdir()
    (tmp_path / "ray" / "ray_current_cluster").write_text(f"127.0.0.1:{port}\n")  # a cluster that has stopped
    with pytest.raises(UserError, match="does not answer"):
        check_launcher(["hydra/launcher=capcli_ray", "hydra.launcher.address=auto"], env=env)


def test_ray_cluster_reachable_and_private(monkeypatch, tmp_path):
    monkeypatch.setattr(checks, "find_spec", lambda name: object())
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        port = server.getsockname()[1]
        check_launcher(["hydra/launcher=capcli_ray", f"hydra.launcher.address=127.0.0.1:{port}"], env={})
        check_launcher(["hydra/launcher=capcli_ray"], env={"RAY_ADDRESS": f"ray://127.0.0.1:{port}"})
    # address=null: the launcher starts a private local Ray, nothing to reach
    check_launcher(["hydra/launcher=capcli_ray", "hydra.launcher.address=null"], env={})


def test_resolve_ray_address():
    assert resolve_ray_address("10.0.0.5:6380", env={}) == ("10.0.0.5", 6380)
    assert resolve_ray_address("ray://head:10001", env={}) == ("head", 10001)
    assert resolve_ray_address("auto", env={"RAY_ADDRESS": "h:1"}) == ("h", 1)


def test_checks_do_not_import_torch():
    import subprocess
    import sys

    code = ("import sys; from capcli.launchers.checks import check_launcher; "
            "check_launcher(['hydra/launcher=joblib']); print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ}, timeout=60)
    assert out.stdout.strip() == "False", out.stderr
