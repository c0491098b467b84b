"""The past-state features extractor against a loop written in the test."""

import torch as th

from sb3_ersac.common.past_block import PastBlockLayout
from sb3_ersac.ersac.policies import PastStateExtractor


def test_extractor_is_masked_mean_over_steps_then_weighted_sum_over_neighbours():
    layout = PastBlockLayout(obs_dim=3, action_dim=2, n_neighbors=2, trajectory_length=3)
    extractor = PastStateExtractor(layout.expanded_space(), 3, 2, 2, 3, past_features_dim=8)
    state = th.randn(4, 3)
    steps = th.randn(4, 2, 3, 5)
    mask = th.tensor([[[1, 1, 0], [1, 0, 0]], [[1, 1, 1], [0, 0, 0]], [[0, 0, 0], [0, 0, 0]], [[1, 0, 0], [1, 1, 1]]]).bool()
    weights = th.tensor([[0.7, 0.3], [1.0, 0.0], [0.0, 0.0], [0.4, 0.6]])
    features = extractor(layout.pack(state, steps, mask, weights))
    assert th.equal(features[:, :3], state)
    for b in range(4):
        expected = th.zeros(8)
        for k in range(2):
            valid = [extractor.past_encoder.step_encoder(steps[b, k, j]) for j in range(3) if mask[b, k, j]]
            if valid:
                expected += weights[b, k] * th.stack(valid).mean(0)
        assert th.allclose(features[b, 3:], expected, atol=1e-6)
