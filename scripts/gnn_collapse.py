"""Why HMT's GNNs collapse on large teams (issue 22, part 5): the cheap diagnostics, on trained checkpoints.

    python scripts/gnn_collapse.py $STORE [--experiment converged] [--teams 20] [--episodes 5] [--json OUT]

For every finished HMT GNN run of the experiment, at each team size of new-teams (4) and large-teams
(8, 10, 15), with the split's own teams and env seeds (split seed 2023, as `capcli evaluate`):

- the scale of the graph layer: the mean L2 norm per robot of the summed messages (pre-ReLU, self included)
  and of the encodings, on every robot-step of greedy episodes;
- greedy quota met (%) and steps, evaluated as trained (sum over neighbours) and with each robot's neighbour
  sum rescaled to the training degree of 3 (``GNNActor.message_degree``), a diagnostic, never a default.

One row per run, size and mode; the summary prints means over seeds per arch.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from capcli.envs import make_env
from capcli.envs.teams import sample_split
from capcli.evaluation.command import env_seed
from capcli.evaluation.rollout import rollout, summarise
from capcli.policies.acting import load_actor
from capcli.policies.gnn import GNNActor

GNN_ARCHS = ("id_gnn", "ca_gnn", "ca_cc_gnn")
SIZES = (("new-teams", 4), ("large-teams", 8), ("large-teams", 10), ("large-teams", 15))
TRAINING_DEGREE = 3.0


def _scale_hooks(actor: GNNActor, sink: dict[str, list[float]]):
    """Record the per-robot norms of the encoder's output and of the aggregate the ReLU sees."""
    def on_encoder(_module, _inputs, out):
        sink["encoding"].append(float(out.norm(dim=-1).mean()))

    def on_phi(_module, _inputs, out):
        sink["message"].append(float(out.norm(dim=-1).mean()))

    return [actor.encoder.register_forward_hook(on_encoder), actor.phi.register_forward_hook(on_phi)]


def _aggregate_norm(actor: GNNActor, obs: torch.Tensor, team, adjacency: torch.Tensor) -> float:
    """Mean per-robot norm of sum_{j in N(i)} w_ij m_j + m_i (what the ReLU of the paper's layer sees)."""
    x = actor.inputs(obs, team)
    e = actor.encoder(x if actor.extra_in_encoder else x[..., : actor.obs_dim])
    m = actor.phi(e)
    w = adjacency.to(m.dtype)
    if actor.message_degree is not None:
        w = w * (actor.message_degree / w.sum(-1, keepdim=True).clamp(min=1.0))
    return float((torch.bmm(w, m) + m).norm(dim=-1).mean())


@torch.no_grad()
def diagnose_run(run_dir: Path, teams: int, episodes: int) -> list[dict]:
    import yaml

    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    actor, _ = load_actor(run_dir / "checkpoints" / "final.pt")
    assert isinstance(actor, GNNActor)
    rows = []
    for split, size in SIZES:
        team = sample_split("hmt", split, size, teams, 2023).repeat_interleave(episodes)
        for mode, degree in (("as trained", None), ("rescaled to degree 3", TRAINING_DEGREE)):
            actor.message_degree = degree
            seed = env_seed(2023, split, size)
            env = make_env("hmt", team.num_envs, size, variant=cfg["env"].get("variant", "paper"), seed=seed,
                           comm_radius=cfg["env"].get("comm_radius"), safety=cfg["env"].get("safety", True),
                           eval_penalty=True)
            obs = env.reset(team)
            aggregate = _aggregate_norm(actor, obs, team, env.adjacency)
            sink: dict[str, list[float]] = {"encoding": [], "message": []}
            hooks = _scale_hooks(actor, sink)
            result = rollout(env, actor, team, greedy=True)
            for h in hooks:
                h.remove()
            summaries = pd.DataFrame(summarise("hmt", result, team, env.max_steps, split, episodes))
            rows.append({"arch": run_dir.parent.name, "seed": run_dir.name, "split": split, "size": size,
                         "mode": mode, "quota_met": 100 * summaries["quota_met"].astype(float).mean(),
                         "steps": summaries["steps"].mean(), "aggregate_norm_at_reset": aggregate,
                         "encoding_norm": float(np.mean(sink["encoding"])),
                         "message_norm": float(np.mean(sink["message"]))})
    actor.message_degree = None
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("store", type=Path)
    parser.add_argument("--experiment", default="converged")
    parser.add_argument("--teams", type=int, default=20)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--json", type=Path, help="also write the rows here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for arch in GNN_ARCHS:
        for seed in args.seeds.split(","):
            run_dir = args.store / args.experiment / "hmt" / arch / f"seed_{seed}"
            if (run_dir / "checkpoints" / "final.pt").is_file():
                rows += diagnose_run(run_dir, args.teams, args.episodes)
    if not rows:
        raise SystemExit(f"error: no finished HMT GNN run of experiment {args.experiment!r} under {args.store} "
                         f"(looked for {args.experiment}/hmt/<id_gnn|ca_gnn|ca_cc_gnn>/seed_<k>/checkpoints/final.pt, "
                         f"seeds {args.seeds})")
    table = pd.DataFrame(rows)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    means = table.groupby(["arch", "mode", "split", "size"], sort=False)[
        ["quota_met", "steps", "aggregate_norm_at_reset", "encoding_norm", "message_norm"]].mean()
    print(means.round(2).to_string())


if __name__ == "__main__":
    main()
