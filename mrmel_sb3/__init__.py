"""mrmel-sb3: Multi-Residual Mixture of Experts Learning for Stable-Baselines3.

The core plugin (this package's top level) needs only SB3 and numpy; the SUMO eco-driving task lives
in :mod:`mrmel_sb3.ecodriving` and needs the ``sumo`` extra; ``MRMELLstmPolicy`` (for sb3-contrib's
``RecurrentPPO``) needs sb3-contrib (the ``contrib`` extra).

Names are imported lazily (PEP 562): ``import mrmel_sb3.ecodriving`` in a SUMO worker process does not
pull in torch and SB3 (about 2 s and 250 MB per process).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from mrmel_sb3.version import __version__

_EXPORTS: dict[str, str] = {
    "ActiveAgentDictRolloutBuffer": "mrmel_sb3.buffers",
    "ActiveAgentRolloutBuffer": "mrmel_sb3.buffers",
    "ActiveDecisionBudget": "mrmel_sb3.callbacks",
    "ExpertUsageCallback": "mrmel_sb3.callbacks",
    "MRMELDistribution": "mrmel_sb3.distributions",
    "ConstantExpert": "mrmel_sb3.experts",
    "Expert": "mrmel_sb3.experts",
    "FunctionExpert": "mrmel_sb3.experts",
    "ZeroExpert": "mrmel_sb3.experts",
    "ExpertMixer": "mrmel_sb3.mixer",
    "MixedAction": "mrmel_sb3.mixer",
    "MRMELController": "mrmel_sb3.mixer",
    "PAPER_POLICY_KWARGS": "mrmel_sb3.policies",
    "PAPER_PPO_KWARGS": "mrmel_sb3.policies",
    "MRMELPolicy": "mrmel_sb3.policies",
    "ActiveVecNormalize": "mrmel_sb3.normalize",
    "MRMELLstmPolicy": "mrmel_sb3.recurrent",
    "make_experts": "mrmel_sb3.registry",
    "MRMELActionSpace": "mrmel_sb3.spaces",
    "MRMELVecEnv": "mrmel_sb3.vec_env",
    "find_mrmel_wrapper": "mrmel_sb3.vec_env",
}

__all__ = [
    "PAPER_POLICY_KWARGS",
    "PAPER_PPO_KWARGS",
    "ActiveAgentDictRolloutBuffer",
    "ActiveAgentRolloutBuffer",
    "ActiveDecisionBudget",
    "ActiveVecNormalize",
    "ConstantExpert",
    "Expert",
    "ExpertMixer",
    "ExpertUsageCallback",
    "FunctionExpert",
    "MRMELActionSpace",
    "MRMELController",
    "MRMELDistribution",
    "MRMELPolicy",
    "MRMELVecEnv",
    "MixedAction",
    "ZeroExpert",
    "__version__",
    "find_mrmel_wrapper",
    "make_experts",
]
# Also resolvable, but not in __all__: it needs sb3-contrib, and ``from mrmel_sb3 import *`` must not.
_OPTIONAL = ("MRMELLstmPolicy",)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'mrmel_sb3' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this hook
    return value


def __dir__() -> list[str]:
    return [*__all__, *_OPTIONAL]


if TYPE_CHECKING:
    from mrmel_sb3.buffers import ActiveAgentDictRolloutBuffer, ActiveAgentRolloutBuffer
    from mrmel_sb3.callbacks import ActiveDecisionBudget, ExpertUsageCallback
    from mrmel_sb3.distributions import MRMELDistribution
    from mrmel_sb3.experts import ConstantExpert, Expert, FunctionExpert, ZeroExpert
    from mrmel_sb3.mixer import ExpertMixer, MixedAction, MRMELController
    from mrmel_sb3.normalize import ActiveVecNormalize
    from mrmel_sb3.policies import PAPER_POLICY_KWARGS, PAPER_PPO_KWARGS, MRMELPolicy
    from mrmel_sb3.recurrent import MRMELLstmPolicy as MRMELLstmPolicy
    from mrmel_sb3.registry import make_experts
    from mrmel_sb3.spaces import MRMELActionSpace
    from mrmel_sb3.vec_env import MRMELVecEnv, find_mrmel_wrapper
