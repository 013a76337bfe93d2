"""RRL(IDM) (residual RL): a learned residual on top of the intelligent driver model, and how much of it to apply.

This example shows

- the IDM expert with parameters of its own (``--time-headway``: the AV's desired time gap; the default
  ones are IntersectionZoo's calibrated human driver), the residual policy's one nominal policy;
- the residual scale at evaluation (:class:`~mrmel_sb3.MRMELController` ``residual_scale``): the trained
  model with its residual scaled by each ``--residual-scales`` value; scale 0 is the IDM expert alone,
  scale 1 the trained policy as it was trained.

Usage::

    python examples/train_rrl_idm.py                  # ~2 minutes on 2 cores, small network
    python examples/train_rrl_idm.py --time-headway 1.5 --residual-scales 0 0.25 0.5 1
    python examples/train_rrl_idm.py --paper --total-timesteps 2000000 --horizon 1000
"""

from __future__ import annotations

from collections.abc import Sequence

from ecodriving_common import (
    Result,
    baseline_episodes,
    evaluate,
    learn,
    make_parser,
    make_ppo,
    make_raw_env,
    parse_settings,
    print_result,
)

from mrmel_sb3 import ActiveVecNormalize, MRMELController, MRMELVecEnv
from mrmel_sb3.ecodriving.experts import IDMExpert


def main(argv: Sequence[str] | None = None) -> dict[str, Result]:
    """Train RRL(IDM), then evaluate it at each residual scale against all human drivers.

    :param argv: command-line arguments (``None``: ``sys.argv[1:]``); see ``--help``
    :return: ``{"rrl_idm x<scale>": result}`` per scale
    """
    parser = make_parser(__doc__)
    parser.add_argument("--time-headway", type=float, default=0.3, help="IDM desired time gap T of the AVs, s")
    parser.add_argument("--residual-scales", type=float, nargs="+", default=[0.0, 0.5, 1.0],
                        help="factors on the residual at evaluation (0: IDM alone)")  # fmt: skip
    args, s = parse_settings(parser, argv)
    if any(scale < 0 for scale in args.residual_scales):
        parser.error("--residual-scales must be >= 0")

    raw = make_raw_env(s)
    active = raw.layout.index("active")
    try:
        idm = IDMExpert(raw.layout, time_headway=args.time_headway, name="idm")
        mixed = MRMELVecEnv(raw, [idm], active_key=active, experts_on_active_only=True)
        env = ActiveVecNormalize(mixed, active_index=active, norm_obs=False, norm_reward=True)
        model = make_ppo(env, s, active)
        learn(model, s, active, "rrl_idm")
        mixer = mixed.mixer
    finally:
        raw.close()

    baseline = baseline_episodes(s)  # the all-human episodes, shared by every scale
    results: dict[str, Result] = {}
    for scale in args.residual_scales:
        # applied = clip(IDM + scale * residual): the trained policy, less or more of its correction
        controller = MRMELController(model, mixer, deterministic=True, residual_scale=scale)
        name = f"rrl_idm x{scale:g}" + (" (IDM alone)" if scale == 0 else "")
        results[name] = evaluate(name, controller, s, baseline)
        print_result(results[name], s)
    return results


# The SUMO simulations run in worker processes (forkserver or spawn): guard the entry point.
if __name__ == "__main__":
    main()
