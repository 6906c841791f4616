"""Commands that neither train nor evaluate never import torch (start-up in a fraction of a second)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

# Runs one capcli command in a fresh interpreter and prints whether torch got imported.
PROBE = """
import json, sys
from capcli.cli import app
try:
    app(json.loads(sys.argv[1]), prog_name="capcli")
except SystemExit as exit_:
    code = exit_.code
except BaseException as err:
    code = repr(err)
else:
    code = 0
print("\\nPROBE", json.dumps({"code": code, "torch": "torch" in sys.modules}))
"""


def _probe(args: list[str], cwd: Path) -> dict:
    proc = subprocess.run([sys.executable, "-c", PROBE, json.dumps(args)], cwd=cwd, capture_output=True, text=True,
                          timeout=120)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("PROBE ")]
    assert line, proc.stdout + proc.stderr
    return json.loads(line[-1][len("PROBE "):]) | {"output": proc.stdout + proc.stderr}


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    from capcli.report._synth import write_store

    root = tmp_path_factory.mktemp("light") / "store"
    write_store(root, seeds=1, teams=1, episodes=1, envs=("hsn",), archs=("ca_mlp",), splits=("new-teams",))
    return root


def test_light_commands_leave_torch_out(store: Path, tmp_path: Path) -> None:
    mcap = next(store.glob("**/eval/new-teams.mcap"))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(mcap.read_bytes()[: mcap.stat().st_size * 2 // 3])
    commands = [
        ["--help"],
        ["train", "--help"],
        ["runs", "--store", str(store)],
        ["report", "--store", str(store), "--out", str(tmp_path / "report")],
        ["store", "repair", str(cut)],
        ["train", "--cfg", "job", "env=hmt", f"store.root={store}"],
    ]
    for args in commands:
        seen = _probe(args, cwd=tmp_path)
        assert not seen["torch"], f"capcli {' '.join(args)} imported torch"
        assert seen["code"] in (0, None), (args, seen["output"][-3000:])
