"""The shared replay buffer: preallocated, ring-wrapping, uniform, small."""

import numpy as np
import torch

from wqe.rl.replay import OUNoise, ReplayBuffer


def test_million_halfcheetah_transitions_fit_in_200_mb():
    buf = ReplayBuffer(1_000_000, 17, 6)
    # obs + next_obs (2 x 17) + action (6) + reward + not_done, float32: 42 * 4 B = 168 B per transition
    assert buf.nbytes() == 1_000_000 * 42 * 4 < 200 * 2**20


def test_ring_wraps_and_keeps_raw_rewards_and_termination():
    buf = ReplayBuffer(3, 1, 1)
    for i in range(5):
        buf.add([i], [i], 10.0 * i, [i + 1], terminated=(i == 4))
    assert len(buf) == 3 and buf.pos == 2
    assert sorted(buf.rew[0].tolist()) == [20.0, 30.0, 40.0]  # the oldest two were overwritten; raw rewards
    assert buf.not_done[buf.rew == 40.0].item() == 0.0 and buf.not_done[buf.rew == 20.0].item() == 1.0


def test_sampling_is_uniform_and_seeded():
    buf = ReplayBuffer(10, 1, 1)
    for i in range(10):
        buf.add([i], [0], 0.0, [0], False)
    counts = np.bincount(buf.sample(20000, torch.Generator().manual_seed(0)).obs[0, :, 0].long().numpy(), minlength=10)
    # 2000 expected per slot; 5 standard deviations of a binomial(20000, 0.1) is 212
    assert np.all(np.abs(counts - 2000) < 212), counts
    a = buf.sample(8, torch.Generator().manual_seed(3)).obs
    b = buf.sample(8, torch.Generator().manual_seed(3)).obs
    assert torch.equal(a, b)
    assert torch.equal(buf.sample(8, torch.Generator().manual_seed(3)).head(4).obs, a[:, :4])


def test_ou_noise_stationary_std_and_reset():
    # x <- 0.85 x + N(0, 1): stationary variance 1 / (1 - 0.85^2) = 3.6036, std 1.898
    ou = OUNoise(2, 0.15, 1.0, np.random.default_rng(0))
    xs = np.array([ou.sample() for _ in range(100_000)])
    assert np.allclose(xs.std(axis=0), np.sqrt(1 / (1 - 0.85**2)), rtol=0.03)
    assert abs(np.corrcoef(xs[:, 0], xs[:, 1])[0, 1]) < 0.02  # independent per dimension
    assert abs(np.corrcoef(xs[1:, 0], xs[:-1, 0])[0, 1] - 0.85) < 0.01  # temporally correlated
    ou.reset()
    assert np.all(ou.x == 0)
