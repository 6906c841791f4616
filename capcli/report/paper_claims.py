"""The paper's claims C1..C7 as data: each a set of pairwise checks between the paper's architectures, with the
words of the paper it tests. ``report.claims`` runs them on the runs that exist and decides a verdict.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import NamedTuple

from capcli.report.spec import METRIC_BY_COLUMN, arch_label

# The paper's architectures and envs, named here rather than taken from the registry: a user's arch appears in
# the tables and figures, never in the paper's claims (add a claim of your own for it).
ID_ARCHS: tuple[str, ...] = ("id_mlp", "id_gnn")
CA_ARCHS: tuple[str, ...] = ("ca_mlp", "ca_gnn", "ca_cc_gnn")
PAPER_ARCHS: tuple[str, ...] = ID_ARCHS + CA_ARCHS
PAPER_ENVS: tuple[str, ...] = ("hmt", "hsn")


class Check(NamedTuple):
    kind: str          # "better" | "comparable" | "no_worse"
    metric: str
    a: str
    b: str
    sizes: tuple[int, ...] = ()
    """The team sizes this check pools; () = all of its claim's."""

    def describe(self) -> str:
        m = METRIC_BY_COLUMN[self.metric].label
        a, b = arch_label(self.a), arch_label(self.b)
        at = f" at size {', '.join(map(str, self.sizes))}" if self.sizes else ""
        if self.kind == "better":
            word = "higher" if METRIC_BY_COLUMN[self.metric].higher_is_better else "lower"
            return f"{a} beats {b} on {m}{at} ({word} is better)"
        if self.kind == "comparable":
            return f"{a} comparable to {b} on {m}{at}"
        more = "less" if METRIC_BY_COLUMN[self.metric].higher_is_better else "more"
        return f"{a} needs no {more} {m} than {b}{at}"


class Margin(NamedTuple):
    """The margin of a "comparable" or "no more than" check, in the metric's own units, fixed before the data."""

    value: float
    reason: str


MARGINS: dict[tuple[str, str], Margin] = {
    ("hmt", "steps"): Margin(5.0, "5 steps, 5% of HMT's 100-step episode: the horizon is the metric's scale, "
                                  "and the paper reads steps as task efficiency (tex:207)"),
    ("hmt", "return"): Margin(0.5, "half a unit of material: under the per_unit rules each unit of quota pays "
                                   "1.0 at most once (0.25 pickup + 0.75 dropoff), so 0.5 is less than one unit "
                                   "delivered more or less"),
    ("hsn", "return"): Margin(10.0, "10 return points at team size 4, about 3% of an untrained policy's return "
                                    "there (-350 at the first update of every converged run): the paper's "
                                    "'comparable' curves (tex:279) end within a band of about that width"),
}
"""Fixed in issue 22 from the metrics' scales, before seeds 3 and 4 of the converged study were trained; not a
share of the observed mean, which would move with the data and with where a reward's zero is."""


@dataclass(frozen=True)
class Claim:
    key: str
    env: str
    split: str
    sizes: tuple[int, ...]
    text: str
    checks: tuple[Check, ...]
    source: str = ""
    """The paper's words this claim tests, with their line in ``capcomm_corl2023.tex``."""
    reading: str = ""
    """One line: where capcli's reading is weaker or stronger than the paper's words, or what it leaves untested."""

    def sizes_of(self, check: Check) -> tuple[int, ...]:
        return check.sizes or self.sizes

    def margin(self, metric: str) -> Margin | None:
        return MARGINS.get((self.env, metric))


PAPER = "capcomm_corl2023.tex"
SOURCES = {
    "C1": f"{PAPER}:195 (Fig. 3 caption): \"capability-aware policies performed comparably to ID-based "
          "policies in terms of both average return [...] and task-specific metrics\"; the abstract (:71): "
          "\"comparable performance on the training set\". The text (:207) says more: \"capability-based "
          "policies took fewer steps per episode [...] to achieve comparable rewards\".",
    "C2": f"{PAPER}:212: \"all capability-aware methods outperformed ID-based methods in return and "
          "task-specific metrics [...] CA(MLP) resulted in fewer steps per episode (lowest mean and variance) "
          "across all team sizes, and outperformed both the other capability-based and communication-enabled "
          "baselines\".",
    "C3": f"{PAPER}:262 (Fig. 5 caption): \"policies that are only aware of capabilities (CA(MLP) and "
          "CA(GNN)) outperformed policies that also communicated capabilities (CA+CC(GNN)) in terms of average "
          "number of steps\".",
    "C4": f"{PAPER}:540 (Fig. 12 caption): \"Policies with capability awareness outperform agent ID methods "
          "at meeting the total material quota with a minimal number of steps when generalizing to new, large "
          "team compositions. Capability-awareness methods without communication of capabilities (i.e. CA(MLP) "
          "& CA(GNN)) outperform methods with capability communication for this task.\"",
    "C5": f"{PAPER}:279-280: \"All policies except CA(MLP) performed comparably [...] Further, CA+CC(GNN) "
          "and ID(GNN) perform similarly but marginally better than the other baselines.\"",
    "C6": f"{PAPER}:312 (Fig. 7 caption): \"capability-based policies consistently outperformed ID-based "
          "baselines in terms of average return [...] combining awareness and communication of capabilities "
          "resulted in the best generalization performance\"; :288: \"CA+CC(GNN) in particular consistently "
          "outperformed all other policies\".",
    "C7": f"{PAPER}:319: \"Both GNN-based policies (CA(GNN) and CA+CC(GNN)) considerably outperform the "
          "CA(MLP) policy [...] CA+CC(GNN) [...] consistently outperforms CA(GNN)\".",
}


def _pairs(kind: str, metric: str, winners, losers, sizes: tuple[int, ...] = ()) -> list[Check]:
    return [Check(kind, metric, a, b, sizes) for a in winners for b in losers if a != b]


def _each_size(checks: list[Check], sizes: tuple[int, ...]) -> list[Check]:
    """Each check once per team size: "at every size" as an intersection over sizes, not a pooled mean."""
    return [c._replace(sizes=(s,)) for c in checks for s in sizes]


def _unique(checks: list[Check]) -> tuple[Check, ...]:
    return tuple(dict.fromkeys(checks))


GOOD_HSN = ("id_mlp", "id_gnn", "ca_gnn", "ca_cc_gnn")

CLAIMS: tuple[Claim, ...] = (
    Claim(
        "C1",
        "hmt",
        "train",
        (4,),
        "HMT, training teams: capability-aware archs need no more steps than ID archs, with comparable return.",
        _unique(_pairs("no_worse", "steps", CA_ARCHS, ID_ARCHS) + _pairs("comparable", "return", CA_ARCHS, ID_ARCHS)),
    ),
    Claim(
        "C2",
        "hmt",
        "new-teams",
        (3, 4, 5),
        "HMT, new teams (3, 4, 5): CA archs beat ID archs on return and steps; CA(MLP) takes the fewest steps; "
        "at each team size.",
        _unique(_each_size(
            _pairs("better", "return", CA_ARCHS, ID_ARCHS)
            + _pairs("better", "steps", CA_ARCHS, ID_ARCHS)
            + _pairs("better", "steps", ("ca_mlp",), ID_ARCHS + CA_ARCHS), (3, 4, 5)
        )),
    ),
    Claim(
        "C3",
        "hmt",
        "new-robots",
        (3, 4, 5),
        "HMT, new robots: CA(MLP) and CA(GNN) need fewer steps than CA+CC(GNN).",
        _unique(_pairs("better", "steps", ("ca_mlp", "ca_gnn"), ("ca_cc_gnn",))),
    ),
    Claim(
        "C4",
        "hmt",
        "large-teams",
        (8, 10, 15),
        "HMT, large teams (8, 10, 15): CA archs beat ID archs on quota met and steps; CA(MLP) and CA(GNN) beat "
        "CA+CC(GNN) on both.",
        _unique(_pairs("better", "quota_met", CA_ARCHS, ID_ARCHS) + _pairs("better", "steps", CA_ARCHS, ID_ARCHS)
                + _pairs("better", "quota_met", ("ca_mlp", "ca_gnn"), ("ca_cc_gnn",))
                + _pairs("better", "steps", ("ca_mlp", "ca_gnn"), ("ca_cc_gnn",))),
    ),
    Claim(
        "C5",
        "hsn",
        "train",
        (4,),
        "HSN, training teams: every arch but CA(MLP) reaches comparable return; CA(MLP) is worse; "
        "CA+CC(GNN) and ID(GNN) are marginally better than the others.",
        _unique(
            [Check("comparable", "return", a, b) for i, a in enumerate(GOOD_HSN) for b in GOOD_HSN[i + 1 :]]
            + _pairs("better", "return", GOOD_HSN, ("ca_mlp",))
            + _pairs("better", "return", ("ca_cc_gnn", "id_gnn"), ("id_mlp", "ca_gnn"))
        ),
    ),
    Claim(
        "C6",
        "hsn",
        "new-teams",
        (3, 4, 5),
        "HSN, new teams: CA+CC(GNN) has the best return; both ID archs are below all CA archs.",
        _unique(
            _pairs("better", "return", ("ca_cc_gnn",), ID_ARCHS + CA_ARCHS)
            + _pairs("better", "return", CA_ARCHS, ID_ARCHS)
        ),
    ),
    Claim(
        "C7",
        "hsn",
        "new-robots",
        (3, 4, 5),
        "HSN, new robots: CA+CC(GNN) > CA(GNN) > CA(MLP) in return.",
        (Check("better", "return", "ca_cc_gnn", "ca_gnn"), Check("better", "return", "ca_gnn", "ca_mlp")),
    ),
)

READINGS = {
    "C1": "weaker than the text (:207, \"fewer steps\"): no more steps than ID, within 5 steps, and a return "
          "within 0.5; one size (4), the training teams'.",
    "C2": "as the text: each check at each of sizes 3, 4 and 5 (\"across all team sizes\"); the \"lowest "
          "variance\" of CA(MLP)'s steps is not tested.",
    "C3": "pooled over sizes 3-5 (the caption's \"average number of steps\"); not at each size.",
    "C4": "both parts of \"meeting the total material quota with a minimal number of steps\" (tex:540): quota "
          "met and steps, pooled over sizes 8, 10 and 15; the second sentence's \"for this task\" read as both "
          "metrics too.",
    "C5": "\"marginally better\" read as better on return and also comparable (within 10 points), so it is "
          "stronger than \"similar\"; the overlap and connectivity metrics are not tested.",
    "C6": "\"consistently\" read as pooled over sizes 3-5, not at each size; return only (the caption's words).",
    "C7": "pooled over sizes 3-5, not at each size; return only.",
}

CLAIMS = tuple(replace(c, source=SOURCES[c.key], reading=READINGS[c.key]) for c in CLAIMS)


def claims_for(pairs: Iterable[tuple[str, str]]) -> tuple[Claim, ...]:
    """The claims to show, from the (env, arch) of a store's runs: all of them when it holds a run of a paper
    architecture on a paper env (a study under way lists what it still misses), () when it holds none (a store of
    plugin runs only): the report then lists no claim rather than C1-C7 inconclusive for want of runs that were
    never meant to be there."""
    held = any(env in PAPER_ENVS and arch in PAPER_ARCHS for env, arch in pairs)
    return CLAIMS if held else ()


NO_CLAIMS = ("# Claims of the paper, checked on this store\n\nNone: the paper's claims C1-C7 are about its "
             f"architectures ({', '.join(PAPER_ARCHS)}) on its envs ({', '.join(PAPER_ENVS)}), and this store "
             "holds no run of them. A claim about a plugin's architecture or env is one you add "
             "(docs/extending.md).")
"""claims.md when ``claims_for`` is empty."""
