"""Algorithm 1 labels: the cumulative-sum fast path against the literal algorithm, on the real tiny pi05."""

import numpy as np
import pytest
from events_factories import LENGTHS, D, shared_checkpoint, shared_dataset

from eventvla.events import labels as L


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    return shared_dataset(tmp_path_factory)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    return shared_checkpoint(tmp_path_factory)


def test_prefix_mse_equals_the_explicit_mean_of_every_prefix():
    rng = np.random.default_rng(0)
    demo, pred = rng.normal(size=(5, 10, 4)), rng.normal(size=(5, 10, 4))
    fast = L.prefix_mse(demo, pred, 7)
    assert fast.shape == (5, 7)
    for i in range(5):
        for k in range(1, 8):
            assert fast[i, k - 1] == pytest.approx(np.mean((demo[i, :k] - pred[i, :k]) ** 2), abs=1e-12)
    # Golden value: one step of error 1 in one of 2 dims, then zero error: MSEs 0.5, 0.25, 1/6.
    demo1 = np.zeros((1, 4, 2))
    demo1[0, 0, 0] = 1.0
    np.testing.assert_allclose(L.prefix_mse(demo1, np.zeros((1, 4, 2)), 3), [[0.5, 0.25, 1 / 6]])
    # A subset of the action dims: the mean runs over those dims only.
    np.testing.assert_allclose(L.prefix_mse(demo1, np.zeros((1, 4, 2)), 3, dims=[1]), [[0.0, 0.0, 0.0]])
    np.testing.assert_allclose(L.prefix_mse(demo1, np.zeros((1, 4, 2)), 3, dims=[0]), [[1.0, 0.5, 1 / 3]])
    np.testing.assert_allclose(L.prefix_mse(demo, pred, 7, dims=[0, 2]),
                               (L.prefix_mse(demo, pred, 7, dims=[0]) + L.prefix_mse(demo, pred, 7, dims=[2])) / 2)


def test_demo_chunks_index_the_actions_of_each_anchor():
    actions = np.arange(20 * 2, dtype=np.float32).reshape(20, 2)
    chunks = L.demo_chunks(actions, 6)
    assert chunks.shape == (15, 6, 2) == (L.num_anchors(20, 6), 6, 2)
    np.testing.assert_array_equal(chunks[4], actions[4:10])
    np.testing.assert_array_equal(chunks[-1], actions[14:20])
    assert L.num_anchors(5, 6) == 0


def test_anchor_seed_is_stable_and_distinct():
    assert L.anchor_seed(0, 3, 7) == L.anchor_seed(0, 3, 7) == 1434695563872650167
    seeds = {L.anchor_seed(s, e, j) for s in range(2) for e in range(5) for j in range(50)}
    assert len(seeds) == 500 and all(0 <= s < 2**63 for s in seeds)


def test_pool_tokens_averages_the_square_grid():
    feats = np.arange(16 * 3, dtype=np.float32).reshape(1, 16, 3)  # 4x4 grid, width 3
    pooled = L.pool_tokens(feats, 2)
    assert pooled.shape == (1, 4, 3)
    grid = feats.reshape(4, 4, 3)
    np.testing.assert_allclose(pooled[0, 0], grid[:2, :2].mean(axis=(0, 1)))
    np.testing.assert_allclose(pooled[0, 3], grid[2:, 2:].mean(axis=(0, 1)))
    with pytest.raises(ValueError, match="square"):
        L.pool_tokens(np.zeros((1, 12, 3)), 2)


@pytest.fixture(scope="module")
def episode(tiny_dataset, tiny_checkpoint):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from eventvla.events.build import EpisodeFrames, episode_actions, episode_ranges
    from eventvla.policy.adapter import load_policy

    ds = LeRobotDataset("local/events_test", root=tiny_dataset)
    start, stop = episode_ranges(ds)[1]
    return load_policy(tiny_checkpoint), EpisodeFrames(ds, start, stop, cache=True), episode_actions(ds, start, stop)


# (1, None) is the plain case of (2, [0, 2]) (pooling and a dim subset on top): slow-marked (10 s)
@pytest.mark.parametrize(("pool", "dims"), [pytest.param(1, None, marks=pytest.mark.slow), (2, [0, 2])])
def test_fast_path_equals_literal_algorithm(episode, pool, dims):
    policy, frames, actions = episode
    horizon, num_k = policy.chunk_size, policy.chunk_size - D
    fast_passes, lit_passes = L.Passes(), L.Passes()
    chunks = list(L.label_episode(policy, frames, actions, 1, 7, D, batch_size=3, pool=pool, passes=fast_passes,
                                  dims=dims))
    lit = L.label_episode_literal(policy, frames, actions, 1, 7, D, pool=pool, passes=lit_passes, dims=dims)
    n_anchor = LENGTHS[1] - horizon + 1
    assert len(lit.score) == n_anchor * num_k
    scores = np.concatenate([c.scores for c in chunks if c.scores is not None])
    assert scores.shape == (n_anchor, num_k)
    np.testing.assert_allclose(scores.reshape(-1), lit.score, rtol=0, atol=1e-6)
    assert lit.score.std() > 0  # labels that vary: the comparison could fail
    # Every frame exactly once and in order; its features equal the literal E_vis of that frame.
    frame_idx = np.concatenate([c.frames for c in chunks])
    np.testing.assert_array_equal(frame_idx, np.arange(LENGTHS[1]))
    feats = np.concatenate([c.features for c in chunks])
    np.testing.assert_allclose(feats[lit.anchor_frame], lit.z_anchor, atol=1e-5)
    np.testing.assert_allclose(feats[lit.current_frame], lit.z_current, atol=1e-5)
    assert feats.shape[2] == 16 // pool**2
    # Work: one encoding per frame against one per anchor plus one per pair.
    assert fast_passes.vision_frames == LENGTHS[1]
    assert fast_passes.policy_frames == n_anchor and fast_passes.encoder_frames == horizon - 1
    assert lit_passes.encoder_frames == n_anchor * (1 + num_k)


def test_labels_depend_on_the_seed_and_reproduce(episode):
    policy, frames, actions = episode

    def scores(seed):
        return np.concatenate([c.scores for c in L.label_episode(policy, frames, actions, 1, seed, D, batch_size=8)
                               if c.scores is not None])

    a, b, c = scores(0), scores(0), scores(1)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-4


def test_short_episode_is_refused(episode):
    policy, frames, actions = episode
    with pytest.raises(ValueError, match="shorter than the chunk size"):
        next(L.label_episode(policy, [frames[i] for i in range(5)], actions[:5], 1, 0, D))


def _scores(chunks) -> np.ndarray:
    return np.concatenate([c.scores for c in chunks if c.scores is not None])


def test_noise_samples_average_the_seeded_draws(episode):
    """K = 2: Â_j is the mean of the draws seeded by sample 0 (the single draw's seed) and sample 1, so the
    label equals the prefix MSE against the mean of two literal predictions; K = 1 is the label of before."""
    policy, frames, actions = episode
    one = _scores(L.label_episode(policy, frames, actions, 1, 7, D, batch_size=8))
    np.testing.assert_array_equal(one, _scores(L.label_episode(policy, frames, actions, 1, 7, D, batch_size=8,
                                                               noise_samples=1)))
    passes = L.Passes()
    two = _scores(L.label_episode(policy, frames, actions, 1, 7, D, batch_size=8, noise_samples=2, passes=passes))
    n_anchor = LENGTHS[1] - policy.chunk_size + 1
    assert passes.policy_frames == 2 * n_anchor  # two draws per anchor
    js = list(range(n_anchor))
    batch = [frames[j] for j in js]
    first, _ = L.predict(policy, batch, [L.anchor_seed(7, 1, j) for j in js], L.Passes())
    second, _ = L.predict(policy, batch, [L.anchor_seed(7, 1, j, 1) for j in js], L.Passes())
    demo = L.normalized(policy, L.demo_chunks(actions, policy.chunk_size))
    np.testing.assert_allclose(two, L.prefix_mse(demo, (first + second) / 2, policy.chunk_size - D), atol=1e-6)
    assert np.abs(two - one).max() > 1e-5 and L.anchor_seed(7, 1, 0, 1) != L.anchor_seed(7, 1, 0)


def test_reference_chunks_and_annotated_markers_label_without_predicting(episode):
    policy, frames, actions = episode
    horizon, num_k = policy.chunk_size, policy.chunk_size - D
    n_anchor = LENGTHS[1] - horizon + 1
    demo = L.demo_chunks(actions, horizon)
    passes = L.Passes()
    exact = _scores(L.label_episode(policy, frames, actions, 1, 7, D, batch_size=4, reference=demo, passes=passes))
    assert exact.shape == (n_anchor, num_k) and np.abs(exact).max() < 1e-10  # the demonstration itself: no error
    assert passes.policy_calls == 0 and passes.encoder_frames == LENGTHS[1]
    off = demo + np.array([0.0, 0.01, 0.0, 0.0], np.float32)  # a constant offset in y: the same error at every k
    shifted = _scores(L.label_episode(policy, frames, actions, 1, 7, D, batch_size=4, reference=off))
    assert shifted.min() > 0 and np.allclose(shifted, shifted[0, 0])
    marked = _scores(L.label_episode(policy, frames, actions, 1, 7, D, batch_size=4, event_frames=[6]))
    # 1 where the marker falls after the anchor and by the current frame: j < 6 <= j + k
    expected = np.array([[float(j < 6 <= j + k) for k in range(1, num_k + 1)] for j in range(n_anchor)])
    np.testing.assert_array_equal(marked, expected)
    assert marked.sum() > 0 and (marked == 0).any()
    with pytest.raises(ValueError, match="reference chunks"):
        next(L.label_episode(policy, frames, actions, 1, 7, D, reference=demo[:2]))
