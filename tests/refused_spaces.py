"""Wrappers that give real envs the observation spaces ERSAC and EMAC must refuse."""

import gymnasium as gym
import numpy as np


class ImageObservation(gym.ObservationWrapper):
    def __init__(self, env):
        super().__init__(env)
        self.observation_space = gym.spaces.Box(0, 255, (3, 1, 1), np.uint8)

    def observation(self, obs):
        return np.zeros((3, 1, 1), np.uint8)


class DictObservation(gym.ObservationWrapper):
    def __init__(self, env):
        super().__init__(env)
        self.observation_space = gym.spaces.Dict({"state": env.observation_space})

    def observation(self, obs):
        return {"state": obs}
