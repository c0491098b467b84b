"""EpisodicExpansion over TD3, TQC and CrossQ: each reduces to its base without the memory, uses the memory with it,
learns, acts the same after a load in a fresh process, and refuses what ERSAC refuses; other bases are refused."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN, PPO, TD3
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import NormalActionNoise

pytest.importorskip("sb3_contrib")

from sb3_contrib import TQC, CrossQ

from sb3_ersac import ERTD3, ERTQC, ERCrossQ
from sb3_ersac.common.expansion import EpisodicExpansion
from sb3_ersac.common.past_block import PastStateExtractor

PAIRS = [(ERTD3, TD3), (ERTQC, TQC), (ERCrossQ, CrossQ)]


def small() -> dict:
    # a fresh dict each time: SB3 writes into the policy_kwargs it is given (use_sde for SAC-like bases)
    return dict(learning_starts=100, batch_size=32, buffer_size=2000, policy_kwargs=dict(net_arch=[32, 32]))


def _snapshot(model) -> dict:
    model.learn(250)
    state = {name: value.clone() for name, value in model.policy.state_dict().items()}
    if getattr(model, "log_ent_coef", None) is not None:
        state["log_ent_coef"] = model.log_ent_coef.detach().clone()
    return state


@pytest.mark.parametrize("expanded, base", PAIRS, ids=lambda cls: cls.__name__)
def test_without_the_memory_it_trains_exactly_like_its_base(expanded, base):
    """eta=0 and use_past_state=False: the same parameters as the base algorithm with the same seed."""
    base_state = _snapshot(base("MlpPolicy", "Pendulum-v1", seed=3, **small()))
    expanded_state = _snapshot(expanded("MlpPolicy", "Pendulum-v1", seed=3, eta=0.0, use_past_state=False, **small()))
    assert base_state.keys() == expanded_state.keys()
    for name, value in expanded_state.items():
        assert th.equal(value, base_state[name]), name


@pytest.mark.parametrize("expanded", [pair[0] for pair in PAIRS], ids=lambda cls: cls.__name__)
def test_with_the_memory_its_networks_read_the_expanded_state_and_reward(expanded):
    model = expanded("MlpPolicy", "Pendulum-v1", seed=0, **small())
    model.learn(200)
    layout = model.retrieval.layout
    assert isinstance(model.policy.actor.features_extractor, PastStateExtractor)
    assert model.observation_space.shape == (3,)  # the env's; only the policy is built on s^e
    assert model.policy.observation_space.shape == layout.expanded_space().shape
    np.random.seed(0)
    samples = model.replay_buffer.sample(16)
    np.random.seed(0)
    drawn = np.random.randint(0, model.replay_buffer.pos, size=16)  # the rows sample() draws (one env column)
    assert samples.observations.shape == (16, layout.expanded_space().shape[0])
    np.testing.assert_allclose(samples.observations[:, :3].numpy(), model.replay_buffer.observations[drawn, 0])
    # r^e = r + eta r^p: Pendulum's neighbours have negative returns, so r^e < r
    stored = model.replay_buffer.rewards[drawn, 0]
    assert (samples.rewards.numpy().ravel() < stored - 1e-6).all()
    assert model.retrieval.memory.n_slots == 200


@pytest.mark.parametrize("expanded", [pair[0] for pair in PAIRS], ids=lambda cls: cls.__name__)
def test_a_loaded_model_in_a_fresh_process_acts_identically(expanded, tmp_path):
    model = expanded("MlpPolicy", "Pendulum-v1", seed=0, **small())
    model.learn(300)
    observations = np.random.default_rng(0).normal(size=(6, 3)).astype(np.float32)
    expected, _ = model.predict(observations, deterministic=True)
    model.save(tmp_path / "model.zip")
    np.save(tmp_path / "obs.npy", observations)
    script = (
        "import sys, numpy as np, sb3_ersac\n"
        "model = getattr(sb3_ersac, sys.argv[1]).load(sys.argv[2])\n"
        "np.save(sys.argv[4], model.predict(np.load(sys.argv[3]), deterministic=True)[0])\n"
    )
    arguments = [expanded.__name__, tmp_path / "model.zip", tmp_path / "obs.npy", tmp_path / "actions.npy"]
    result = subprocess.run([sys.executable, "-c", script, *map(str, arguments)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    np.testing.assert_array_equal(np.load(tmp_path / "actions.npy"), expected)


@pytest.mark.parametrize("expanded", [pair[0] for pair in PAIRS], ids=lambda cls: cls.__name__)
def test_policy_predict_takes_the_expanded_observation_and_names_the_two_ways_to_act(expanded):
    model = expanded("MlpPolicy", "Pendulum-v1", seed=0, **small())
    model.learn(150)
    observations = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
    with pytest.raises(ValueError, match=r"model\.policy\.predict\(model\.expand_observation\(obs\)\)"):
        model.policy.predict(observations)
    actions, _ = model.policy.predict(model.expand_observation(observations), deterministic=True)
    np.testing.assert_array_equal(actions, model.predict(observations, deterministic=True)[0])


@pytest.mark.parametrize("expanded", [pair[0] for pair in PAIRS], ids=lambda cls: cls.__name__)
def test_refusals_are_ersacs(expanded, tmp_path):
    name = expanded.__name__
    with pytest.raises(ValueError, match=f"{name} does not support n_steps=3"):
        expanded("MlpPolicy", "Pendulum-v1", n_steps=3)
    with pytest.raises(ValueError, match=f"{name} needs a Box action space"):
        expanded("MlpPolicy", "CartPole-v1")
    with pytest.raises(ValueError, match="eta must be a finite number"):
        expanded("MlpPolicy", "Pendulum-v1", eta=float("nan"))
    with pytest.raises(ValueError, match="needs an episodic replay buffer"):
        expanded("MlpPolicy", "Pendulum-v1", replay_buffer_class=dict)
    with pytest.raises(ValueError, match=f"{name} got n_neighbors=500 but buffer_size=200"):
        expanded("MlpPolicy", "Pendulum-v1", n_neighbors=500, buffer_size=200)
    with pytest.raises(ValueError, match="past_features_dim must be an integer of at least 1"):
        expanded("MlpPolicy", "Pendulum-v1", past_features_dim=0)
    with pytest.raises(TypeError, match="use_past_state must be True or False"):
        expanded("MlpPolicy", "Pendulum-v1", use_past_state="no")
    base = next(base for cls, base in PAIRS if cls is expanded)
    base("MlpPolicy", "Pendulum-v1", **small()).save(tmp_path / "base.zip")
    with pytest.raises(ValueError, match=f"has no episodic_memory.pt: it was not saved by {name}.save"):
        expanded.load(tmp_path / "base.zip")


def test_an_unsupported_base_is_refused_in_one_sentence():
    with pytest.raises(TypeError, match=r"cannot extend DQN: its train\(\) is not known to read observations only"):

        class ERDQN(EpisodicExpansion, DQN):
            pass

    with pytest.raises(TypeError, match="cannot extend PPO: it is on-policy: it has no replay buffer"):

        class ERPPO(EpisodicExpansion, PPO):
            pass


# Seed 0, one torch thread, 64-64 networks, learning_starts 500; each base's rl-zoo3 Pendulum settings where it
# has them (TD3: lr 1e-3, gamma 0.98, Gaussian noise 0.1; TQC: lr 1e-3, with ERSAC's initial temperature 0.1).
# Measured on the 2-core development machine, evaluation env seeded 1 (10 episodes): ERTD3 at 10 000 steps
# -138.4, ERTQC at 6 000 steps -400.7 (it solves most starts, not all: std 450.7), ERCrossQ at 5 000 steps
# -193.3. Unseeded, ERTQC's figure moved between -448 and -702 from run to run. A random policy scores about -1200.
LEARNING = {
    ERTD3: dict(
        steps=10_000,
        threshold=-400,
        kwargs=dict(learning_rate=1e-3, gamma=0.98, action_noise=NormalActionNoise(np.zeros(1), 0.1 * np.ones(1))),
    ),
    ERTQC: dict(steps=6000, threshold=-700, kwargs=dict(learning_rate=1e-3, ent_coef="auto_0.1")),
    ERCrossQ: dict(steps=5000, threshold=-500, kwargs={}),
}


@pytest.mark.slow
@pytest.mark.parametrize("expanded", list(LEARNING), ids=lambda cls: cls.__name__)
def test_it_learns_pendulum(expanded):
    """Each algorithm learns: seeded training and a seeded evaluation env, so the figure is the same every run."""
    setting = LEARNING[expanded]
    model = expanded(
        "MlpPolicy", "Pendulum-v1", learning_starts=500, buffer_size=20_000, seed=0,
        policy_kwargs=dict(net_arch=[64, 64]), **setting["kwargs"],
    )  # fmt: skip
    model.learn(setting["steps"])
    evaluation_env = Monitor(gym.make("Pendulum-v1"))
    evaluation_env.reset(seed=1)  # the same 10 starts every run: a half-trained policy solves some and not others
    mean_reward, _ = evaluate_policy(model, evaluation_env, n_eval_episodes=10, deterministic=True)
    assert mean_reward >= setting["threshold"], mean_reward
