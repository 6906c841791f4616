"""Policy architectures (one actor shared by every robot, plus the centralised critic) and the
use of a trained actor: ``load_actor``, ``act``, ``sample_actions``.

Evaluation and replay need only this package, the envs and the store, never the trainer.
"""

from capcli.policies.acting import act, load_actor, sample_actions
from capcli.policies.critic import CentralCritic
from capcli.policies.registry import ARCHS, ArchSpec, get_arch, make_actor, make_critic

__all__ = ["ARCHS", "ArchSpec", "CentralCritic", "act", "get_arch", "load_actor", "make_actor", "make_critic",
           "sample_actions"]
