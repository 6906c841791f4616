"""Zero-shot evaluation: the store-level command (``command``) and the batched rollout (``rollout``).

Needs the policies, the envs and the store; never the trainer (``capcli.ppo``).
"""

from capcli.evaluation.command import env_seed, evaluate_run, evaluate_store
from capcli.evaluation.options import EvalOptions, Outcome

__all__ = ["EvalOptions", "Outcome", "env_seed", "evaluate_run", "evaluate_store"]
