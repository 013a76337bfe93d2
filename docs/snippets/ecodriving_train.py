from stable_baselines3 import PPO

from mrmel_sb3 import (
    ActiveAgentRolloutBuffer,
    ActiveDecisionBudget,
    ActiveVecNormalize,
    ExpertUsageCallback,
    MRMELPolicy,
    MRMELVecEnv,
)
from mrmel_sb3.ecodriving.callbacks import SimMetricsCallback
from mrmel_sb3.ecodriving.experts import paper_expert_pool
from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv


def main() -> None:
    # IntersectionZoo's real Salt Lake City tasks (intersection x approach), split by intersection.
    splits = ScenarioSet.from_intersectionzoo("salt-lake-city").split_by_intersection()
    train_set = ScenarioSet([ctx.replace(penetration=1.0) for ctx in splits["train"].subsample(2, seed=0)])

    # One SB3 env per AV slot of each SUMO simulation (here 1 simulation, 16 slots, 200 s episodes).
    raw = EcoDrivingVecEnv(train_set, n_sims=1, slots_per_sim=16, horizon=200.0, seed=0)
    active = raw.layout.index("active")  # column of the slot's "active" flag in the observation
    try:
        # The paper's pool of five (GLOSA, IDM, +0.1, -0.1, zero) on the raw, physical observation.
        mixed = MRMELVecEnv(raw, paper_expert_pool(raw.layout), active_key=active, experts_on_active_only=True)
        # The env scales its own observations: normalise rewards, with statistics from occupied slots only.
        env = ActiveVecNormalize(mixed, active_index=active, norm_obs=False, norm_reward=True)
        model = PPO(
            MRMELPolicy,
            env,
            n_steps=64,
            batch_size=256,
            policy_kwargs={"net_arch": [64, 64], "active_index": active},  # inference on occupied slots only
            rollout_buffer_class=ActiveAgentRolloutBuffer,  # train on occupied slots only
            rollout_buffer_kwargs={"active_index": active},
            seed=0,
        )
        # Budget in AV decisions (occupied slot-steps), not SB3 timesteps: empty slots do not count.
        budget = ActiveDecisionBudget(512, active_index=active)
        # SimMetricsCallback logs the simulations' traffic metrics (sim/co2_per_vehicle, ...) per rollout.
        model.learn(10**9, callback=[ExpertUsageCallback(), SimMetricsCallback(), budget])
        print(model.av_decisions, "AV decisions,", model.num_timesteps, "slot-steps")
    finally:
        raw.close()


# The SUMO simulations run in worker processes (forkserver or spawn): guard the entry point.
if __name__ == "__main__":
    main()
