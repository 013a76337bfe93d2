"""MRTL (multi-residual task learning): a one-expert pool, GLOSA, and a learned residual on top of it.

With a single expert the gate has nothing to choose: the policy learns only the residual, a correction
of GLOSA's acceleration. This example shows

- a one-expert pool, with the residual bounded by ``residual_bounds`` (``--residual-bound``: here at most
  ±1 m/s² around GLOSA, instead of the default half the action range, ±3 m/s²);
- what the residual adds: the trained model beside GLOSA alone (the expert object itself drives the AVs),
  both against the all-human baseline on the same held-out tasks.

Usage::

    python examples/train_mrtl.py                     # ~2 minutes on 2 cores, small network
    python examples/train_mrtl.py --paper --total-timesteps 2000000 --horizon 1000 --residual-bound 3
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
from mrmel_sb3.ecodriving.experts import GLOSAExpert


def main(argv: Sequence[str] | None = None) -> dict[str, Result]:
    """Train MRTL, then evaluate it and GLOSA alone on held-out tasks against all human drivers.

    :param argv: command-line arguments (``None``: ``sys.argv[1:]``); see ``--help``
    :return: ``{"glosa": result, "mrtl": result}``
    """
    parser = make_parser(__doc__)
    parser.add_argument("--residual-bound", type=float, default=1.0, help="largest |residual| around GLOSA, m/s²")
    args, s = parse_settings(parser, argv)

    raw = make_raw_env(s)
    active = raw.layout.index("active")
    glosa = GLOSAExpert(raw.layout)
    try:
        # The pool is [GLOSA]: the applied action is clip(GLOSA + residual), residual in ±residual_bound.
        mixed = MRMELVecEnv(raw, [glosa], residual_bounds=args.residual_bound, active_key=active,
                            experts_on_active_only=True)  # fmt: skip
        env = ActiveVecNormalize(mixed, active_index=active, norm_obs=False, norm_reward=True)
        model = make_ppo(env, s, active)
        learn(model, s, active, "mrtl")
        mixer = mixed.mixer
    finally:
        raw.close()

    baseline = baseline_episodes(s)  # the all-human episodes, shared by both evaluations
    results = {
        "glosa": evaluate("glosa", glosa, s, baseline),  # the expert alone: no residual, no training
        "mrtl": evaluate("mrtl", MRMELController(model, mixer, deterministic=True), s, baseline),
    }
    for result in results.values():
        print_result(result, s)
    gain = results["mrtl"].emission_benefit - results["glosa"].emission_benefit
    print(f"\nwhat the residual adds: {gain:+.2f} points of emission benefit over GLOSA alone")
    return results


# The SUMO simulations run in worker processes (forkserver or spawn): guard the entry point.
if __name__ == "__main__":
    main()
