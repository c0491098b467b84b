"""Save/load: a loaded ERSAC acts exactly as before saving, in a fresh process; buffers round-trip."""

import json
import subprocess
import sys
import zipfile

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env

from sb3_ersac import ERSAC

SMALL = dict(learning_starts=100, batch_size=32, buffer_size=1000, policy_kwargs=dict(net_arch=[32, 32]), seed=0)


def probe_observations(n=20):
    env = gym.make("Pendulum-v1")
    env.reset(seed=123)
    return np.stack([env.observation_space.sample() for _ in range(n)])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    model = ERSAC("MlpPolicy", "Pendulum-v1", **SMALL)
    model.learn(400)
    path = tmp_path_factory.mktemp("model") / "ersac_pendulum"
    model.save(path)
    return model, path.with_suffix(".zip")


def test_loaded_model_in_a_fresh_process_acts_identically(trained, tmp_path):
    model, path = trained
    obs = probe_observations()
    np.save(tmp_path / "obs.npy", obs)
    expected, _ = model.predict(obs, deterministic=True)
    script = (
        "import json, sys, numpy as np\n"
        "from sb3_ersac import ERSAC\n"
        "model = ERSAC.load(sys.argv[1])\n"
        "actions, _ = model.predict(np.load(sys.argv[2]), deterministic=True)\n"
        "print(json.dumps({'actions': actions.tolist(), 'slots': model.replay_buffer.memory.n_slots}))\n"
    )
    out = subprocess.run([sys.executable, "-c", script, str(path), str(tmp_path / "obs.npy")], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["slots"] == 400  # the memory came back, not an empty one
    np.testing.assert_array_equal(np.array(result["actions"], dtype=np.float32), expected)


def test_loaded_memory_matters_for_acting(trained):
    model, path = trained
    loaded = ERSAC.load(path)
    obs = probe_observations()
    expected, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], expected)
    fresh = ERSAC("MlpPolicy", "Pendulum-v1", **SMALL)
    fresh.set_parameters(str(path))
    with pytest.warns(UserWarning, match="memory is empty"):
        without_memory, _ = fresh.predict(obs, deterministic=True)
    assert not np.array_equal(without_memory, expected)


def test_model_trained_with_two_envs_loads_for_one_env(tmp_path):
    model = ERSAC("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=2, seed=0), **SMALL)
    model.learn(300)
    model.save(tmp_path / "two")
    loaded = ERSAC.load(tmp_path / "two.zip", env=gym.make("Pendulum-v1"))
    obs = probe_observations()
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    loaded.learn(50)  # and it keeps training with one env on the two-column memory


def test_loading_with_another_buffer_size_is_refused(trained):
    _, path = trained
    with pytest.raises(ValueError, match="buffer_size"):
        ERSAC.load(path, buffer_size=10)


def test_replay_buffer_round_trip_and_resume(trained, tmp_path):
    model, path = trained
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = ERSAC.load(path, env=gym.make("Pendulum-v1"))
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    original, restored = model.replay_buffer, loaded.replay_buffer
    np.testing.assert_array_equal(original.observations, restored.observations)
    np.testing.assert_array_equal(original.rewards, restored.rewards)
    for key in ("state", "state_action"):
        np.testing.assert_array_equal(original.memory.keys(key), restored.memory.keys(key))
    for name in ("episode", "step", "observations"):
        np.testing.assert_array_equal(getattr(original.memory, name), getattr(restored.memory, name))
    assert restored.memory.observations is restored.observations  # pickled once, with the buffer
    assert restored.pos == original.pos
    loaded.learn(200, reset_num_timesteps=False)
    assert loaded.num_timesteps == 600
    assert restored.memory.n_slots == 600


def test_a_replay_buffer_saved_with_other_memory_settings_is_refused(tmp_path):
    a = ERSAC("MlpPolicy", "Pendulum-v1", buffer_size=1000, learning_starts=50, seed=0)
    a.learn(100)
    a.save_replay_buffer(tmp_path / "rb")
    b = ERSAC("MlpPolicy", "Pendulum-v1", buffer_size=1000, n_neighbors=3, learning_starts=50, seed=0)
    before = b.replay_buffer
    with pytest.raises(ValueError, match="n_neighbors=2, but this model has n_neighbors=3"):
        b.load_replay_buffer(tmp_path / "rb.pkl")
    assert b.replay_buffer is before  # the model is left as it was
    b.learn(60)


def test_load_refuses_to_override_memory_settings(trained):
    _, path = trained
    with pytest.raises(ValueError, match="cannot override 'key_dim'"):
        ERSAC.load(path, custom_objects={"key_dim": 4})
    with pytest.raises(ValueError, match=r"cannot override 'n_neighbors' \(saved 2, given 3\)"):
        ERSAC.load(path, n_neighbors=3)
    with pytest.raises(ValueError, match="cannot override 'use_past_state'"):
        ERSAC.load(path, use_past_state=1)  # equal to True, but not the same setting


def test_load_takes_memory_settings_equal_to_the_saved_ones(trained):
    """Defect: rl-zoo3's -i passes the config's settings to load, which refused even the saved values."""
    model, path = trained
    loaded = ERSAC.load(path, eta=model.eta, n_neighbors=2, buffer_size=model.buffer_size, custom_objects={"key_dim": 10})
    assert (loaded.eta, loaded.n_neighbors, loaded.key_dim) == (model.eta, 2, 10)


def test_loading_a_stock_sac_zip_gets_one_sentence(tmp_path):
    from stable_baselines3 import SAC

    SAC("MlpPolicy", "Pendulum-v1", buffer_size=100).save(tmp_path / "sac")
    with pytest.raises(ValueError, match=r"not saved by ERSAC\.save"):
        ERSAC.load(tmp_path / "sac.zip")


def test_a_plain_sac_refuses_an_ersac_replay_buffer_in_one_sentence(tmp_path):
    """Defect: SAC.load_replay_buffer(<ERSAC buffer>) trained on, and failed deep in torch (mat1 and mat2 shapes)."""
    from stable_baselines3 import SAC

    ersac = ERSAC("MlpPolicy", "Pendulum-v1", buffer_size=1000, learning_starts=50, seed=0)
    ersac.learn(100).save_replay_buffer(tmp_path / "rb")
    sac = SAC("MlpPolicy", "Pendulum-v1", buffer_size=1000, learning_starts=0, seed=0)
    sac.load_replay_buffer(tmp_path / "rb.pkl")
    with pytest.raises(ValueError, match=r"does not expand its observations .*ERSAC\.load_replay_buffer"):
        sac.learn(5)
    ersac = ERSAC("MlpPolicy", "Pendulum-v1", buffer_size=1000, learning_starts=0, seed=0)
    ersac.load_replay_buffer(tmp_path / "rb.pkl")  # its own algorithm claims it
    ersac.learn(5)


def test_saved_model_grows_with_the_stored_rows_not_the_capacity(tmp_path):
    """Defect: the memory saved views of its capacity-sized tensors, and torch.save wrote their whole storage
    (an ERTD3 zip was 244 MB after 300 steps at SB3's default buffer of a million)."""
    from sb3_ersac import ERTD3

    model = ERTD3("MlpPolicy", "Pendulum-v1", learning_starts=100, seed=0)
    assert model.buffer_size == 1_000_000
    model.learn(300)
    model.save(tmp_path / "t")
    with zipfile.ZipFile(tmp_path / "t.zip") as archive:
        # TD3's 400-300 networks and their optimisers are the rest of the zip (about 6.6 MB)
        assert archive.getinfo("episodic_memory.pt").file_size < 1_000_000


def test_training_on_after_a_load_keeps_the_saved_memory_and_appends(tmp_path):
    """Defect: loaded without its replay buffer, the model's new buffer wrote from row 0 over the memory's
    oldest episodes (800 rows held after 800 + 300 steps)."""
    model = ERSAC("MlpPolicy", "Pendulum-v1", learning_starts=100, batch_size=32, buffer_size=5000, seed=0)
    model.learn(800)
    model.save(tmp_path / "m")
    saved = model.retrieval.memory
    loaded = ERSAC.load(tmp_path / "m.zip", env=gym.make("Pendulum-v1"))
    memory = loaded.retrieval.memory
    assert loaded.replay_buffer.pos == 800 and memory.observations is loaded.replay_buffer.observations
    np.testing.assert_array_equal(loaded.replay_buffer.observations[:800], model.replay_buffer.observations[:800])
    loaded.learn(300, reset_num_timesteps=False)
    memory = loaded.retrieval.memory
    assert memory.n_slots == 1100 and loaded.replay_buffer.pos == 1100
    np.testing.assert_array_equal(memory.observations[:800], saved.observations[:800])
    np.testing.assert_array_equal(memory.episode[:800], saved.episode[:800])
    assert (memory.episode[800:1100] >= saved.next_episode_id).all()  # the new steps are new episodes
