"""Experts by name: build an expert pool from strings and mappings (YAML configs, rl-zoo3, the CLI).

An *expert spec* is one of:

- a built-in name: ``"zero"``, ``"const_acc"``, ``"const_dec"`` (task-independent), ``"glosa"``, ``"idm"``
  (the human driver), ``"idm_av"`` (IDM with the AV vType's parameters: what SUMO does with an AV left to
  itself; not in the paper's pool), ``"sumo"`` (hands the step over to SUMO's own driver of the AV,
  :class:`~mrmel_sb3.ecodriving.experts.SUMODriverExpert`; not in the paper's pool) (eco-driving; they
  need the ``sumo`` extra and are imported only when used);
- an import path ``"package.module:Factory"`` (or ``"package.module.Factory"``): a class or function
  called with the spec's keyword arguments, e.g. ``"mrmel_sb3.experts_pendulum:BalanceExpert"``;
- a mapping ``{"name": <built-in name or import path>, **kwargs}``: keyword arguments for the factory;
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

#: Built-in expert names, in the paper's order.
BUILTIN_EXPERTS: tuple[str, ...] = ("glosa", "idm", "const_acc", "const_dec", "zero", "idm_av", "sumo")
#: Keys of a mapping spec that are not keyword arguments of the factory.
NAME_KEY = "name"
LABEL_KEY = "label"


@dataclass(frozen=True)
class ExpertContext:
    """What the registry knows about the task when it builds a built-in expert.

    :param action_dim: dimension d of the task's action (size of ``zero``, of the ``const_*`` vectors)
    :param layout: eco-driving ``ObservationLayout`` read by ``glosa`` and ``idm`` (default layout when ``None``)
    """

    action_dim: int = 1
    layout: Any = None


def _call(who: str, factory: Callable[..., Any], kwargs: Mapping[str, Any]) -> Any:
    """Call ``factory(**kwargs)`` after checking the keywords against its signature (clear message, no masking)."""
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

    return _call("'zero'", zero, kwargs)


def _const_acc(context: ExpertContext, kwargs: dict[str, Any]) -> Expert:
    def const_acc(value: float = 0.1, name: str = "const_acc") -> Expert:
        return _constant(context, value, name, +1.0)

    return _call("'const_acc'", const_acc, kwargs)


def _const_dec(context: ExpertContext, kwargs: dict[str, Any]) -> Expert:
    def const_dec(value: float = 0.1, name: str = "const_dec") -> Expert:
        return _constant(context, value, name, -1.0)

    return _call("'const_dec'", const_dec, kwargs)


def _eco_layout(context: ExpertContext) -> Any:
    # Imported here: the eco-driving subpackage is optional (sumo extra) and the core must import without it.
    from mrmel_sb3.ecodriving.observation import ObservationLayout

    return context.layout if context.layout is not None else ObservationLayout()


def _glosa(context: ExpertContext, kwargs: dict[str, Any]) -> Expert:
    from mrmel_sb3.ecodriving.experts import GLOSAExpert

    return _call("'glosa'", GLOSAExpert, {"layout": _eco_layout(context), **kwargs})


def _idm(context: ExpertContext, kwargs: dict[str, Any]) -> Expert:
    from mrmel_sb3.ecodriving.experts import IDMExpert

    return _call("'idm'", IDMExpert, {"layout": _eco_layout(context), **kwargs})


def _idm_av(context: ExpertContext, kwargs: dict[str, Any]) -> Expert:
    # What SUMO does with an AV left to itself: its IDM with the AV vType's parameters (not in the paper's
    # pool, whose IDM is the human driver).
    from mrmel_sb3.ecodriving.experts import IDMExpert, av_idm_params

    defaults = {**av_idm_params(), "name": "idm_av"}
    return _call("'idm_av'", IDMExpert, {"layout": _eco_layout(context), **defaults, **kwargs})


def _sumo(context: ExpertContext, kwargs: dict[str, Any]) -> Expert:
    from mrmel_sb3.ecodriving.experts import SUMODriverExpert

    return _call("'sumo'", SUMODriverExpert, {"layout": _eco_layout(context), **kwargs})


_BUILTINS: dict[str, Callable[[ExpertContext, dict[str, Any]], Expert]] = {
    "glosa": _glosa,
    "idm": _idm,
    "const_acc": _const_acc,
    "const_dec": _const_dec,
    "zero": _zero,
    "idm_av": _idm_av,
    "sumo": _sumo,
}


def _allowed() -> str:
    return f"allowed: {list(BUILTIN_EXPERTS)} or an import path 'package.module:Class'"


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

    :param spec: built-in name, import path, ``{"name": ..., **kwargs}`` mapping, or an expert object
    :param action_dim: the task's action dimension d (for built-ins)
    :param layout: eco-driving observation layout (for ``glosa`` / ``idm``)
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
    expert = _call(repr(name), factory, kwargs)
    if not isinstance(getattr(expert, "name", None), str) or not callable(getattr(expert, "act", None)):
        raise ValueError(
            f"expert {name!r} built {expert!r}, which is not an expert (needs a str `name` and `act(obs)`)"
        )
    return expert


def make_experts(specs: Sequence[ExpertSpec], action_dim: int = 1, layout: Any = None) -> list[Expert]:
    """Build a pool of experts from specs, in order.

    :param specs: one spec per expert (see the module docstring)
    :param action_dim: the task's action dimension d (for built-ins)
    :param layout: eco-driving observation layout (for ``glosa`` / ``idm``)
    :return: the experts
    """
    if isinstance(specs, str | Mapping) or not isinstance(specs, Sequence):
        raise ValueError(f"experts={specs!r} is invalid; give a list of experts or expert specs, e.g. ['zero']")
    return [make_expert(spec, action_dim=action_dim, layout=layout) for spec in specs]
