"""``ContextGate``: one expert per context (a task, an episode), chosen from the context's features.

MRMEL's per-step gate is credited with one vehicle's return. Where what an expert is worth shows only in
the whole fleet's outcome (others' emissions, the approach's throughput), that credit cannot find it: a
vehicle that leaves a jam-prone glide to another driver gains little itself. A context gate is credited
with the fleet's outcome instead. It is fit as an offline *full-information contextual bandit*: every
expert drives each training context once, its cost (a fleet outcome, lower is better) is recorded, and a
softmax policy over the experts minimises its expected regret,

.. math::

    \\min_\\theta \\frac{1}{n} \\sum_i \\sum_k \\pi_\\theta(k \\mid x_i)\\,
    \\frac{c_{ik} - \\min_j c_{ij}}{\\bar r} + \\lambda \\lVert W \\rVert^2,

where :math:`\\bar r` is the mean regret (the scale of the costs drops out). Contexts whose costs differ
most weigh most, which is what an aggregate over contexts (a ratio of sums) rewards.

The module knows nothing of SUMO: features and costs are arrays.

.. code-block:: python

    gate = ContextGate(["glosa", "sumo"], ["demand", "cycle"]).fit(features, costs)
    gate.choose(new_features)  # index of the chosen expert per row
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["ContextGate"]

FILE_FORMAT = "mrmel-sb3-context-gate"
FILE_VERSION = 1


class ContextGate:
    """A softmax policy over experts, conditioned on per-context features.

    :param expert_names: the experts it chooses among, in order (at least two)
    :param feature_names: names of the feature columns, in order (at least one)
    :param l2: weight of the L2 penalty on the weights (features are standardised, so it is scale-free)
    :param hidden: width of one tanh hidden layer; ``0`` for a linear gate
    """

    def __init__(
        self, expert_names: Sequence[str], feature_names: Sequence[str], l2: float = 0.1, hidden: int = 0
    ) -> None:
        self.expert_names = [str(n) for n in expert_names]
        self.feature_names = [str(n) for n in feature_names]
        if len(self.expert_names) < 2 or len(set(self.expert_names)) != len(self.expert_names):
            raise ValueError(
                f"ContextGate: expert_names={self.expert_names!r} is invalid; need two or more distinct names"
            )
        if not self.feature_names:
            raise ValueError("ContextGate: feature_names=[] is invalid; need at least one feature")
        if not (isinstance(l2, int | float) and math.isfinite(l2) and l2 >= 0):
            raise ValueError(f"ContextGate: l2={l2!r} is invalid; must be finite and >= 0")
        if not isinstance(hidden, int) or isinstance(hidden, bool) or hidden < 0:
            raise ValueError(f"ContextGate: hidden={hidden!r} is invalid; must be an integer >= 0 (0: linear)")
        self.l2, self.hidden = float(l2), int(hidden)
        self._mean = np.zeros(len(self.feature_names))
        self._std = np.ones(len(self.feature_names))
        self._net: Any = None

    @property
    def fitted(self) -> bool:
        """Whether :meth:`fit` (or :meth:`load`) has run."""
        return self._net is not None

    def _check_features(self, features: np.ndarray, who: str) -> np.ndarray:
        x = np.asarray(features, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != len(self.feature_names):
            raise ValueError(
                f"ContextGate.{who}: features of shape {x.shape} are invalid; need (n, {len(self.feature_names)}) "
                f"columns {self.feature_names}"
            )
        if not np.isfinite(x).all():
            raise ValueError(
                f"ContextGate.{who}: features hold NaN or inf (row {int(np.argwhere(~np.isfinite(x))[0, 0])})"
            )
        return x

    def _build(self) -> Any:
        import torch as th

        n_in, n_out = len(self.feature_names), len(self.expert_names)
        if self.hidden:
            return th.nn.Sequential(th.nn.Linear(n_in, self.hidden), th.nn.Tanh(), th.nn.Linear(self.hidden, n_out))
        return th.nn.Linear(n_in, n_out)

    def fit(
        self,
        features: np.ndarray,
        costs: np.ndarray,
        iterations: int = 3000,
        learning_rate: float = 0.05,
        seed: int = 0,
    ) -> ContextGate:
        """Fit on every expert's measured cost in each context (full information).

        :param features: context features, shape ``(n, F)``
        :param costs: each expert's cost per context, shape ``(n, K)``, lower is better
        :param iterations: full-batch Adam steps
        :param learning_rate: Adam's step size
        :param seed: initialisation seed
        :return: ``self``
        """
        import torch as th

        x = self._check_features(features, "fit")
        c = np.asarray(costs, dtype=np.float64)
        if c.shape != (len(x), len(self.expert_names)):
            raise ValueError(
                f"ContextGate.fit: costs of shape {c.shape} are invalid; need ({len(x)}, {len(self.expert_names)}), "
                f"one column per expert of {self.expert_names}"
            )
        if not np.isfinite(c).all():
            raise ValueError("ContextGate.fit: costs hold NaN or inf; drop the contexts without a measured cost")
        if len(x) < 2:
            raise ValueError(f"ContextGate.fit: {len(x)} context(s) is too few; need at least 2")
        self._mean, self._std = x.mean(axis=0), x.std(axis=0)
        self._std[self._std < 1e-9] = 1.0  # a constant feature carries no information; keep it at 0
        regret = c - c.min(axis=1, keepdims=True)
        scale = regret.mean()
        with th.random.fork_rng():  # the caller's torch RNG stream stays untouched
            th.manual_seed(int(seed))
            net = self._build()
        xt = th.as_tensor((x - self._mean) / self._std, dtype=th.float32)
        rt = th.as_tensor(regret / scale if scale > 0 else regret, dtype=th.float32)
        weights = [p for name, p in net.named_parameters() if name.endswith("weight")]
        opt = th.optim.Adam(net.parameters(), lr=learning_rate)
        for _ in range(int(iterations)):
            expected = (th.softmax(net(xt), dim=1) * rt).sum(dim=1).mean()
            loss = expected + self.l2 * sum((w**2).sum() for w in weights)
            opt.zero_grad()
            loss.backward()
            opt.step()
        self._net = net.eval()
        return self

    def probabilities(self, features: np.ndarray) -> np.ndarray:
        """The gate's probability of each expert per context, shape ``(n, K)``.

        :param features: context features, shape ``(n, F)``
        """
        import torch as th

        if self._net is None:
            raise ValueError("ContextGate: not fitted yet; call fit() or ContextGate.load() first")
        x = self._check_features(features, "probabilities")
        with th.no_grad():
            logits = self._net(th.as_tensor((x - self._mean) / self._std, dtype=th.float32))
            return th.softmax(logits, dim=1).numpy().astype(np.float64)

    def choose(self, features: np.ndarray) -> np.ndarray:
        """The most likely expert per context (index into :attr:`expert_names`), shape ``(n,)``.

        :param features: context features, shape ``(n, F)``
        """
        return np.argmax(self.probabilities(features), axis=1)

    def save(self, path: str | Path) -> Path:
        """Save to a ``.pt`` file (weights, standardisation, names and settings).

        :param path: destination
        """
        import torch as th

        if self._net is None:
            raise ValueError("ContextGate: not fitted yet; nothing to save")
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        th.save(
            {
                "format": FILE_FORMAT,
                "version": FILE_VERSION,
                "expert_names": self.expert_names,
                "feature_names": self.feature_names,
                "l2": self.l2,
                "hidden": self.hidden,
                "mean": self._mean.tolist(),
                "std": self._std.tolist(),
                "state": self._net.state_dict(),
            },
            tmp,
        )
        tmp.replace(path)  # a crash never leaves half a gate
        return path

    @classmethod
    def load(cls, path: str | Path) -> ContextGate:
        """Load a gate saved by :meth:`save`.

        :param path: the ``.pt`` file
        """
        import torch as th

        data = th.load(Path(path), map_location="cpu", weights_only=True)
        if not isinstance(data, dict) or data.get("format") != FILE_FORMAT:
            raise ValueError(f"ContextGate.load: {str(path)!r} is not a context gate file")
        if data.get("version") != FILE_VERSION:
            raise ValueError(
                f"ContextGate.load: {str(path)!r} has version {data.get('version')!r}; this reads {FILE_VERSION}"
            )
        gate = cls(data["expert_names"], data["feature_names"], l2=data["l2"], hidden=data["hidden"])
        gate._mean, gate._std = np.asarray(data["mean"]), np.asarray(data["std"])
        net = gate._build()
        net.load_state_dict(data["state"])
        gate._net = net.eval()
        return gate
