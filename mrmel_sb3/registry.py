"""Experts by name: build an expert pool from strings and mappings (YAML configs, rl-zoo3, the CLI).

An *expert spec* is one of:

- a registered name: ``"zero"``, ``"const_acc"``, ``"const_dec"`` (task-independent, always there), or a
  name a task package registered with :func:`register_expert` when it was imported: ``import
  mrmel_sb3.ecodriving`` (the ``sumo`` extra) adds ``"glosa"``, ``"idm"`` (the human driver), ``"idm_av"``
  (IDM with the AV vType's parameters: what SUMO does with an AV left to itself) and ``"sumo"`` (hands the
  step over to SUMO's own driver of the AV); the last two are not in the paper's pool;
- an import path ``"package.module:Factory"`` (or ``"package.module.Factory"``): a class or function
  called with the spec's keyword arguments, e.g. ``"mrmel_sb3.experts_pendulum:BalanceExpert"``;
- a mapping ``{"name": <registered name or import path>, **kwargs}``: keyword arguments for the factory;
  the optional key ``"label"`` is passed as the factory's ``name`` argument (the expert's name in logs),
  e.g. ``{"name": "const_acc", "value": 0.2, "label": "acc_0.2"}``;
- an expert object, used as is.

:class:`~mrmel_sb3.MRMELVecEnv` and :class:`~mrmel_sb3.ExpertMixer` accept specs wherever they accept
experts, so an rl-zoo3 hyperparameter file can name a pool::

    vec_env_wrapper:
      - mrmel_sb3.MRMELVecEnv:
          experts: [zero, {name: const_acc, value: 0.2}, "mrmel_sb3.experts_pendulum:BalanceExpert"]
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mrmel_sb3.experts import ConstantExpert, Expert, ZeroExpert

ExpertSpec = str | Mapping[str, Any] | Expert

#: The task-independent expert names, registered by this module.
CORE_EXPERTS: tuple[str, ...] = ("const_acc", "const_dec", "zero")
#: Keys of a mapping spec that are not keyword arguments of the factory.
NAME_KEY = "name"
LABEL_KEY = "label"


@dataclass(frozen=True)
class ExpertContext:
    """What the registry knows about the task when it builds a built-in expert.

    :param action_dim: dimension d of the task's action (size of ``zero``, of the ``const_*`` vectors)
    :param layout: the task's observation layout, for the experts that read it (the eco-driving
        ``ObservationLayout`` of ``glosa`` and ``idm``; their default layout when ``None``)
    """

    action_dim: int = 1
    layout: Any = None


def call_checked(who: str, factory: Callable[..., Any], kwargs: Mapping[str, Any]) -> Any:
    """``factory(**kwargs)`` after checking the keywords against its signature (one clear message).

    :param who: the expert, as named in the message
    :param factory: the class or function to call
    :param kwargs: its keyword arguments
    """
    try:
        inspect.signature(factory).bind(**kwargs)
    except TypeError as err:
        raise ValueError(f"expert {who}: keyword arguments {sorted(kwargs)} are invalid ({err})") from None
    except ValueError:  # no signature available (some builtins): let the call decide
        pass
    return factory(**kwargs)


def _constant(context: ExpertContext, value: float, name: str, sign: float) -> Expert:
    preset = ConstantExpert.acceleration if sign > 0 else ConstantExpert.deceleration
    expert = preset(value, name=name)  # validates value > 0
    if context.action_dim > 1:
        return ConstantExpert(np.full(context.action_dim, sign * value, dtype=np.float32), name=name)
    return expert


def _zero(context: ExpertContext, kwargs: dict[str, Any]) -> Expert:
    def zero(action_dim: int | None = None, name: str = "zero") -> Expert:
        return ZeroExpert(context.action_dim if action_dim is None else action_dim, name=name)

    return call_checked("'zero'", zero, kwargs)


def _const_acc(context: ExpertContext, kwargs: dict[str, Any]) -> Expert:
    def const_acc(value: float = 0.1, name: str = "const_acc") -> Expert:
        return _constant(context, value, name, +1.0)

    return call_checked("'const_acc'", const_acc, kwargs)


def _const_dec(context: ExpertContext, kwargs: dict[str, Any]) -> Expert:
    def const_dec(value: float = 0.1, name: str = "const_dec") -> Expert:
        return _constant(context, value, name, -1.0)

    return call_checked("'const_dec'", const_dec, kwargs)


#: Builds a registered expert from the task context and the spec's keyword arguments.
ExpertBuilder = Callable[[ExpertContext, dict[str, Any]], Expert]

_BUILTINS: dict[str, ExpertBuilder] = {"const_acc": _const_acc, "const_dec": _const_dec, "zero": _zero}


def register_expert(name: str, builder: ExpertBuilder) -> None:
    """Make ``name`` a spec that builds an expert (a task package registers its experts when imported).

    Registering a name again with the same builder does nothing (a module imported twice); another
    builder for a taken name is refused.

    :param name: the spec name (no ``:`` or ``.``, which spell import paths)
    :param builder: ``builder(context, kwargs) -> expert``; ``kwargs`` are the spec's keyword arguments
    """
    if not name or is_import_path(name):
        raise ValueError(f"register_expert: name={name!r} is invalid; use a plain name without ':' or '.'")
    known = _BUILTINS.get(name)
    if known is not None and known is not builder:
        raise ValueError(f"register_expert: expert {name!r} is already registered to {known!r}")
    _BUILTINS[name] = builder


def registered_experts() -> tuple[str, ...]:
    """Names of the registered experts, in registration order (the core's first)."""
    return tuple(_BUILTINS)


def _allowed() -> str:
    hint = "" if "glosa" in _BUILTINS else " (the eco-driving experts register on `import mrmel_sb3.ecodriving`)"
    return f"allowed: {list(_BUILTINS)} or an import path 'package.module:Class'{hint}"


def is_import_path(name: str) -> bool:
    """Whether ``name`` is spelled as an import path (``module:attr`` or ``module.attr``).

    :param name: an expert name
    """
    return ":" in name or "." in name


def resolve_import_path(path: str) -> Any:
    """The object an import path names: ``"package.module:attr"`` or ``"package.module.attr"``.

    :param path: the import path
    :raise ValueError: when the module cannot be imported or has no such attribute
    """
    module_name, sep, attr = path.partition(":")
    if not sep:
        module_name, _, attr = path.rpartition(".")
    if not module_name or not attr:
        raise ValueError(f"expert {path!r} is invalid; an import path looks like 'package.module:Class'")
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"expert {path!r}: cannot import module {module_name!r} ({err})") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"expert {path!r}: module {module_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj


def make_expert(spec: ExpertSpec, action_dim: int = 1, layout: Any = None) -> Expert:
    """Build one expert from a spec (see the module docstring).

    :param spec: registered name, import path, ``{"name": ..., **kwargs}`` mapping, or an expert object
    :param action_dim: the task's action dimension d (for registered experts)
    :param layout: the task's observation layout (for registered experts that read it)
    :return: the expert
    """
    if isinstance(spec, str):
        name, kwargs = spec, {}
    elif isinstance(spec, Mapping):
        if not isinstance(spec.get(NAME_KEY), str):
            raise ValueError(
                f"expert spec {dict(spec)!r} is invalid; a mapping needs a string {NAME_KEY!r} key ({_allowed()})"
            )
        kwargs = {k: v for k, v in spec.items() if k != NAME_KEY}
        name = spec[NAME_KEY]
        if LABEL_KEY in kwargs:
            kwargs["name"] = kwargs.pop(LABEL_KEY)
    else:
        if not isinstance(getattr(spec, "name", None), str) or not callable(getattr(spec, "act", None)):
            raise ValueError(
                f"expert {spec!r} is invalid; an expert needs a str `name` and `act(obs)` (or give a name or mapping)"
            )
        return spec
    if name in _BUILTINS:
        return _BUILTINS[name](ExpertContext(action_dim=action_dim, layout=layout), kwargs)
    if not is_import_path(name):
        raise ValueError(f"expert {name!r} is unknown; {_allowed()}")
    factory = resolve_import_path(name)
    if not callable(factory):
        raise ValueError(f"expert {name!r} is not callable (it is {factory!r}); name a class or a factory function")
    expert = call_checked(repr(name), factory, kwargs)
    if not isinstance(getattr(expert, "name", None), str) or not callable(getattr(expert, "act", None)):
        raise ValueError(
            f"expert {name!r} built {expert!r}, which is not an expert (needs a str `name` and `act(obs)`)"
        )
    return expert


def make_experts(specs: Sequence[ExpertSpec], action_dim: int = 1, layout: Any = None) -> list[Expert]:
    """Build a pool of experts from specs, in order.

    :param specs: one spec per expert (see the module docstring)
    :param action_dim: the task's action dimension d (for registered experts)
    :param layout: the task's observation layout (for registered experts that read it)
    :return: the experts
    """
    if isinstance(specs, str | Mapping) or not isinstance(specs, Sequence):
        raise ValueError(f"experts={specs!r} is invalid; give a list of experts or expert specs, e.g. ['zero']")
    return [make_expert(spec, action_dim=action_dim, layout=layout) for spec in specs]
