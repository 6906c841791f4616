"""What produced a report's numbers: each env's training setup, the evaluation settings, the
code's revision and the share of the paper's budget, so that every verdict says what it rests on.

A *setup* is every config value that changes what a run learns (env rules, architecture
settings, algorithm, budget). The seed and the architecture's name vary inside one setup by
design; bookkeeping (log and checkpoint intervals, device, threads) is not part of it. Runs of
different setups in one env are never pooled: ``check_setups`` refuses them and names the keys
that differ, and so does ``check_evaluations`` for episode files of one split written with
different evaluation settings.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import pandas as pd

from capcli.errors import UserError
from capcli.report.spec import SPLIT_TITLE, arch_label, arch_sort_key, env_title, paper_total_steps
from capcli.schema import incidental_paths

SETUP_GROUPS = ("env", "arch", "algo")
NOT_SETUP = frozenset({"env.name", "arch.name"} | {p for p in incidental_paths() if p.split(".")[0] in SETUP_GROUPS})
"""Keys of the setup groups that vary by design (the names) or that the schema marks incidental (they cannot
change what a run learns). The paper's budget is such a label: the report takes it from the env's spec
(``EnvSpec.paper_total_steps``) whatever a config says, since configs built before the study knew each env's
budget say 20M for HMT."""
EVAL_KEYS = ("split_seed", "sizes", "teams_per_size", "episodes_per_team", "stochastic")


def _describe_advantage(a: dict[str, Any]) -> str:
    if a["advantage"] == "gae":
        return f"GAE(lambda={a['gae_lambda']:g})"
    return f"{a['nstep']}-step returns, target critic hard-copied every {a['target_update_every']} updates"


ALGO_SHOWN: tuple[tuple[str, Callable[[dict[str, Any]], str]], ...] = (
    ("advantage estimator", _describe_advantage),
    ("epochs x minibatches", lambda a: f"{a['update_epochs']} x {a['num_minibatches']}"),
    ("advantage normalisation", lambda a: "per minibatch" if a["norm_adv"] else "none"),
    ("advantages", lambda a: "recomputed every epoch" if a.get("advantages_per_epoch") else "once per update"),
    ("learning rate", lambda a: f"{a['learning_rate']:g}" + (" (annealed to 0)" if a.get("anneal_lr") else "")),
    ("batch (num_envs x num_steps)", lambda a: f"{a['num_envs']} x {a['num_steps']}"),
    ("gamma, clip, entropy coef", lambda a: f"{a['gamma']:g}, {a['clip_coef']:g}, {a['ent_coef']:g}"),
    ("time-limit ends", lambda a: "bootstrapped" if a.get("bootstrap_truncation", True) else "treated as terminal"),
    ("team resample", lambda a: f"every {a['resample_every']} episodes"),
)
"""The algorithm settings a reader needs to judge a verdict, in words."""


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in d.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _schema_defaults() -> dict[str, Any]:
    from capcli.schema import TrainConfig

    return _flatten({g: v for g, v in dataclasses.asdict(TrainConfig()).items() if g in SETUP_GROUPS})


def _hashable(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


def run_setups(runs: list, configs: dict[str, dict], records: dict[str, dict]) -> pd.DataFrame:
    """One row per run with a readable config: identity, every setup key (the schema's default
    where an older config lacks a key), capcli version, git revision and env steps trained."""
    defaults = _schema_defaults()
    rows = []
    for run in runs:
        config = configs.get(run.name)
        if config is None:
            continue
        flat = {**defaults, **_flatten({g: config.get(g) or {} for g in SETUP_GROUPS})}
        record = records.get(run.name, {})
        rows.append({"run": run.name, "env": run.env, "arch": run.arch, "seed": run.seed,
                     "capcli": str(record.get("capcli", "?")), "git_rev": revision(record),
                     "plugins": plugin_codes(record),
                     "steps_done": record.get("steps"),
                     **{k: _hashable(v) for k, v in flat.items() if k not in NOT_SETUP}})
    return pd.DataFrame(rows)


def plugin_codes(record: dict) -> str:
    """The plugin code a run was trained with (run.json's ``plugins``), as one text: '' for capcli's own."""
    from capcli.provenance import code_label

    recorded = record.get("plugins")
    entries = [e for e in (recorded.values() if isinstance(recorded, dict) else ()) if isinstance(e, dict)]
    return "; ".join(code_label(e) for e in entries)


def plugin_code_caveats(frame: pd.DataFrame) -> list[str]:
    """REPORT.md's lines at a glance when the runs pool several versions of one plugin's code (as they say for
    capcli's revisions)."""
    if frame.empty or "plugins" not in frame:
        return []
    by_plugin: dict[str, dict[str, int]] = {}
    for text in frame["plugins"]:
        for label in filter(None, str(text).split("; ")):
            name = label.split(" (", 1)[0]
            by_plugin.setdefault(name, {})
            by_plugin[name][label] = by_plugin[name].get(label, 0) + 1
    return [f"**runs from {len(codes)} versions of plugin {name}'s code**: "
            + "; ".join(f"{label} ({n} run{'s' * (n != 1)})" for label, n in sorted(codes.items()))
            for name, codes in sorted(by_plugin.items()) if len(codes) > 1]


def revision(record: dict) -> str:
    """The capcli revision a run was trained at, as its run.json records it ('?' when it does not)."""
    return str(record.get("git_rev") or record.get("revision") or "?")


def setup_keys(frame: pd.DataFrame) -> list[str]:
    """The setup columns every run of ``frame`` shares: those of the schema's groups, less an architecture's
    own settings (``own_arch_keys``), which only its runs have."""
    own = set(own_arch_keys(frame))
    return [c for c in frame.columns if "." in c and c.split(".")[0] in SETUP_GROUPS and c not in own]


def own_arch_keys(frame: pd.DataFrame) -> list[str]:
    """``arch.*`` columns that are not capcli's common arch settings: a plugin architecture's hyper-parameters
    (its config class's fields), compared among that architecture's runs only."""
    from capcli.schema import ArchConfig

    common = {f"arch.{f.name}" for f in dataclasses.fields(ArchConfig)}
    return [c for c in frame.columns if c.startswith("arch.") and c not in common]


def _differences(frame: pd.DataFrame, keys: list[str], label: str) -> list[str]:
    out = []
    for key in keys:
        counts = frame[key].astype(str).value_counts().sort_index()
        if len(counts) > 1:
            values = ", ".join(f"{value} ({n} {label}{'s' * (n != 1)})" for value, n in counts.items())
            out.append(f"{key}: {values}")
    return out


def check_setups(frame: pd.DataFrame, experiment: str, compare: Sequence[str] = ()) -> None:
    """UserError naming the keys that differ when one env's runs mix setups (other than the keys ``compare``
    names: ``capcli report --compare``)."""
    if frame.empty:
        return
    problems, keys = [], set()
    for env, runs in frame.groupby("env", sort=True):
        differing = [k for k in setup_keys(runs) if k not in compare and runs[k].astype(str).nunique() > 1]
        diffs = _differences(runs, differing, "run")
        for arch, own in runs.groupby("arch", sort=True):  # an arch's own settings, among its runs only
            mine = [k for k in own_arch_keys(own) if k not in compare and own[k].notna().any()
                    and own[k].astype(str).nunique() > 1]
            differing += mine
            diffs += [f"{arch} {d}" for d in _differences(own, mine, "run")]
        keys.update(differing)
        if diffs:
            problems.append(f"{env}: " + "; ".join(diffs))
    if problems:
        named = ",".join(sorted(keys | set(compare)))
        raise UserError(
            f"experiment {experiment!r} mixes training setups within an env, and a report never pools them:\n  "
            + "\n  ".join(problems)
            + f"\nTo put the setups side by side, compare them: `capcli report --compare {named}`. Or keep each "
            "setup in an experiment of its own (train with experiment.name=NAME), or retrain the odd runs with "
            "the same settings as the rest."
        )


def eval_settings(metadata: dict[str, Any]) -> dict[str, Any]:
    """The evaluation settings recorded in an episode file's metadata."""
    teams = metadata.get("teams") or {}
    per_size = sorted({len(t.get("ids", [])) for t in teams.values()}) if isinstance(teams, dict) else []
    return {
        "split_seed": metadata.get("split_seed"),
        "sizes": tuple(metadata.get("sizes") or ()),
        "teams_per_size": per_size[0] if len(per_size) == 1 else tuple(per_size),
        "episodes_per_team": metadata.get("episodes_per_team"),
        "stochastic": bool(metadata.get("stochastic", False)),
    }


def expected_episodes(metadata: dict[str, Any]) -> int | None:
    """How many episodes an episode file was written to hold: teams x episodes per team over its sizes,
    else its ``num_episodes`` (unless ``capcli store repair`` rewrote that to the salvaged count)."""
    teams, per_team = metadata.get("teams"), metadata.get("episodes_per_team")
    if isinstance(teams, dict) and teams and isinstance(per_team, int):
        return sum(len(t.get("ids", [])) for t in teams.values() if isinstance(t, dict)) * per_team
    count = metadata.get("num_episodes")
    return count if isinstance(count, int) and not metadata.get("repaired_from") else None


def check_evaluations(evals: pd.DataFrame, experiment: str) -> None:
    """UserError when the episode files of one env and split were written with different settings."""
    if evals.empty:
        return
    problems = []
    for (env, split), files in evals.groupby(["env", "split"], sort=True):
        diffs = _differences(files, list(EVAL_KEYS), "file")
        if diffs:
            problems.append(f"{env}/{split}: " + "; ".join(diffs))
    if problems:
        raise UserError(
            f"experiment {experiment!r} holds episode files of one split evaluated with different settings, "
            "and a report never pools them:\n  " + "\n  ".join(problems)
            + "\nRe-run `capcli evaluate --force` with one set of options for every run."
        )


@dataclass
class EnvSetup:
    """One env's runs, all of one setup, and how they were evaluated."""

    env: str
    setup: dict[str, Any]
    archs: list[str]
    seeds: list[int]
    revisions: list[str]
    versions: list[str]
    evaluation: dict[str, dict[str, Any]] = field(default_factory=dict)
    plugins: list[str] = field(default_factory=list)
    """The plugin code its runs were trained with (``plugin_codes``), each once."""

    @property
    def budget(self) -> int:
        return int(self.setup["algo.total_steps"])

    @property
    def paper_budget(self) -> int | None:
        """The env spec's fact (``EnvSpec.paper_total_steps``), never a config's default."""
        return paper_total_steps(self.env)

    @property
    def budget_share(self) -> float | None:
        return self.budget / self.paper_budget if self.paper_budget else None

    @property
    def preliminary(self) -> str | None:
        """'preliminary (N% of the paper's budget)' when trained below the paper's budget."""
        share = self.budget_share
        if share is None or share >= 1.0:
            return None
        return f"preliminary ({_percent(share)} of the paper's budget)"


def _percent(share: float) -> str:
    return f"{share:.0%}" if share >= 0.01 else f"{share * 100:.2g}%"


def env_setups(frame: pd.DataFrame, evals: pd.DataFrame) -> dict[str, EnvSetup]:
    """Per env, its one setup (call ``check_setups`` first) and its evaluation settings per split."""
    out: dict[str, EnvSetup] = {}
    if frame.empty:
        return out
    for env, runs in frame.groupby("env", sort=True):
        first = runs.iloc[0]
        setup = {k: first[k] for k in setup_keys(runs)}
        evaluation = {}
        if not evals.empty:
            for split, files in evals[evals["env"] == env].groupby("split"):
                evaluation[split] = {k: files.iloc[0][k] for k in EVAL_KEYS}
        out[env] = EnvSetup(
            env, setup, sorted(runs["arch"].unique(), key=arch_sort_key), sorted(int(s) for s in runs["seed"].unique()),
            sorted(runs["git_rev"].unique()), sorted(runs["capcli"].unique()), evaluation,
            sorted({p for text in runs.get("plugins", ()) for p in str(text).split("; ") if p}))
    return out


def _short_rev(rev: str) -> str:
    return rev[:12] + ("+dirty" if rev.endswith("+dirty") else "")


def _steps(n: int) -> str:
    return f"{n / 1e6:g}M" if n >= 1_000_000 else f"{n / 1e3:g}k" if n >= 1000 else str(n)


def render_setups(setups: dict[str, EnvSetup]) -> str:
    """Markdown: per env, the budget and its share of the paper's, algorithm, env and arch settings,
    seeds, code revision and evaluation settings."""
    if not setups:
        return "No run configs could be read, so the setup is unknown."
    envs = list(setups)
    rows: list[tuple[str, list[str]]] = []

    def add(label: str, fn: Callable[[EnvSetup], str]) -> None:
        rows.append((label, [fn(setups[e]) for e in envs]))

    def budget(s: EnvSetup) -> str:
        text = f"{_steps(s.budget)} env steps per run"
        if s.paper_budget and (share := s.budget_share) is not None:
            text += f" = {_percent(share)} of the paper's {_steps(s.paper_budget)}"
        return text + (" (**preliminary**)" if s.preliminary else "")

    add("training budget", budget)
    def algo_value(fn: Callable[[dict[str, Any]], str]) -> Callable[[EnvSetup], str]:
        return lambda s: fn({k.split(".", 1)[1]: v for k, v in s.setup.items() if k.startswith("algo.")})

    for label, fn in ALGO_SHOWN:
        add(label, algo_value(fn))
    add("env rules (variant)", lambda s: f"`{s.setup.get('env.variant')}`")
    add("env options", lambda s: ", ".join(f"{k.split('.', 1)[1]}={s.setup[k]}" for k in sorted(s.setup)
                                           if k.startswith("env.") and k not in ("env.variant",
                                                                                 "env.paper_total_steps")))
    add("architectures", lambda s: ", ".join(arch_label(a) for a in s.archs))
    add("arch settings", lambda s: ", ".join(f"{k.split('.', 1)[1]}={s.setup[k]}" for k in sorted(s.setup)
                                             if k.startswith("arch.")))
    add("seeds", lambda s: ", ".join(map(str, s.seeds)))
    add("capcli version, git revision",
        lambda s: "; ".join(s.versions) + ", " + "; ".join(_short_rev(r) for r in s.revisions))
    if any(s.plugins for s in setups.values()):
        add("plugin code (version, source)", lambda s: "; ".join(s.plugins) or "none (capcli's own)")
    splits = sorted({sp for s in setups.values() for sp in s.evaluation}, key=lambda sp: list(SPLIT_TITLE).index(sp)
                    if sp in SPLIT_TITLE else 99)
    for split in splits:
        def evaluation(s: EnvSetup, split=split) -> str:
            e = s.evaluation.get(split)
            if e is None:
                return "not evaluated"
            sizes = ", ".join(map(str, e["sizes"]))
            mode = "stochastic" if e["stochastic"] else "greedy"
            return (f"sizes {sizes}; {e['teams_per_size']} teams x {e['episodes_per_team']} episodes; "
                    f"split seed {e['split_seed']}; {mode} actions")
        add(f"evaluation: {SPLIT_TITLE.get(split, split)}", evaluation)
    head = "| setting | " + " | ".join(env_title(e) for e in envs) + " |"
    lines = [head, "|---|" + "---|" * len(envs)]
    lines += [f"| {label} | " + " | ".join(cells) + " |" for label, cells in rows]
    return "\n".join(lines)
