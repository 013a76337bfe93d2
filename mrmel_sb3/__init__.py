"""mrmel-sb3: Multi-Residual Mixture of Experts Learning for Stable-Baselines3.

The core plugin (this package's top level) needs only SB3 and numpy; the SUMO eco-driving task lives
in :mod:`mrmel_sb3.ecodriving` and needs the ``sumo`` extra.
"""

from mrmel_sb3.buffers import ActiveAgentDictRolloutBuffer, ActiveAgentRolloutBuffer
from mrmel_sb3.callbacks import ExpertUsageCallback
from mrmel_sb3.distributions import MRMELDistribution
from mrmel_sb3.experts import ConstantExpert, Expert, FunctionExpert, ZeroExpert
from mrmel_sb3.mixer import ExpertMixer, MixedAction, MRMELController
from mrmel_sb3.policies import PAPER_POLICY_KWARGS, PAPER_PPO_KWARGS, MRMELPolicy
from mrmel_sb3.spaces import MRMELActionSpace
from mrmel_sb3.vec_env import MRMELVecEnv, find_mrmel_wrapper
from mrmel_sb3.version import __version__

__all__ = [
    "PAPER_POLICY_KWARGS",
    "PAPER_PPO_KWARGS",
    "ActiveAgentDictRolloutBuffer",
    "ActiveAgentRolloutBuffer",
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
]
