"""Zero-shot evaluation: the store-level command (``command``) and the batched rollout (``rollout``).

Needs the policies, the envs and the store; never the trainer (``capcli.ppo``).
"""

from capcli.evaluation.command import EvalOptions, Outcome, env_seed, evaluate_run, evaluate_store

__all__ = ["EvalOptions", "Outcome", "env_seed", "evaluate_run", "evaluate_store"]
