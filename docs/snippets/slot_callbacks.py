import tempfile
from pathlib import Path

from stable_baselines3 import PPO

from mrmel_sb3 import ActiveAgentRolloutBuffer, ActiveDecisionBudget, ActiveVecNormalize, MRMELPolicy, MRMELVecEnv
from mrmel_sb3.ecodriving.scenarios import ScenarioSet
from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv
from mrmel_sb3.experiments.checkpoints import CheckpointEveryCallback, latest_checkpoint


def main() -> None:
    tasks = ScenarioSet.from_intersectionzoo("salt-lake-city", penetration=1.0).subsample(2, seed=0)
    raw = EcoDrivingVecEnv(tasks, n_sims=1, slots_per_sim=16, horizon=200.0, seed=0)
    active = raw.layout.index("active")
    try:
        env = ActiveVecNormalize(
            MRMELVecEnv(raw, ["glosa", "idm", "zero"], active_key=active), active_index=active, norm_obs=False
        )
        model = PPO(
            MRMELPolicy,
            env,
            n_steps=64,
            batch_size=256,
            rollout_buffer_class=ActiveAgentRolloutBuffer,
            rollout_buffer_kwargs={"active_index": active},
        )
        folder = Path(tempfile.mkdtemp())
        callbacks = [
            ActiveDecisionBudget(1000, active_index=active),  # counts model.av_decisions, stops at the budget
            CheckpointEveryCallback(folder, freq=500, unit="av_decisions"),  # reads model.av_decisions
        ]
        model.learn(10**9, callback=callbacks)  # the budget callback stops training
        print(model.av_decisions, model.num_timesteps, latest_checkpoint(folder))
    finally:
        raw.close()


if __name__ == "__main__":
    main()
