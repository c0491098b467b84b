"""Learning is tested by learning: short real runs that must reach a reward."""

import gymnasium as gym
import pytest
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_ersac import ERSAC


@pytest.mark.slow
def test_ersac_learns_pendulum_within_8000_steps():
    """ERSAC, seed 0, paper settings (lr 1e-3, learning_starts 1000, ent_coef auto_0.1, batch 256),
    reaches a mean evaluation reward of at least -400 on Pendulum-v1 within 8 000 steps.

    Measured on the 2-core development machine (one torch thread, machine shared with other jobs):
    -125.0 +/- 53.9, and this test took 232 s (docs/results-core.md). Stock SAC reaches about -150.
    """
    model = ERSAC("MlpPolicy", "Pendulum-v1", seed=0)
    model.learn(8000)
    mean_reward, _ = evaluate_policy(model, Monitor(gym.make("Pendulum-v1")), n_eval_episodes=10, deterministic=True)
    assert mean_reward >= -400, mean_reward
