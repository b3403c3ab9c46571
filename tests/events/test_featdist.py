"""The training-free feature-distance score: its maths, the per-episode fast path against the module,
and the camera choice (eventvla.events.featdist)."""

import math

import _decoder_fixtures as fx
import numpy as np
import pytest
import torch

from eventvla.events.featdist import (
    FeatureDistance,
    camera_subsets,
    camera_weights,
    choose_cameras,
    pair_camera_ms,
    scores_from_ms,
    subset_aurocs,
)
from eventvla.events.shards import EventStore
from eventvla.events.train import event_pair_mask, gather_features, load_pairs


def test_score_is_the_rms_difference_over_the_chosen_cameras():
    za = torch.zeros(1, 2, 2, 2)
    zn = torch.zeros(1, 2, 2, 2)
    zn[0, 0] = 3.0  # camera 0 differs by 3 everywhere, camera 1 not at all
    assert FeatureDistance(2)(za, zn).item() == pytest.approx(math.sqrt(9 / 2))
    assert FeatureDistance(2, cameras=[0])(za, zn).item() == pytest.approx(3.0)
    assert FeatureDistance(2, cameras=[1])(za, zn).item() == 0.0
    # weights passed at call time win over the default ones (the bundle passes a task's cameras)
    assert FeatureDistance(2)(za, zn, camera_weights(2, [0])).item() == pytest.approx(3.0)
    # symmetric, zero on identical features, and the same ranking as the plain L2 norm
    z1, z2 = torch.randn(4, 2, 3, 5), torch.randn(4, 2, 3, 5)
    fd = FeatureDistance(2)
    assert torch.allclose(fd(z1, z2), fd(z2, z1)) and fd(z1, z1).abs().max() == 0
    l2 = (z2 - z1).flatten(1).norm(dim=1)
    assert torch.allclose(fd(z1, z2), l2 / math.sqrt(2 * 3 * 5), atol=1e-6)
    with pytest.raises(ValueError, match="non-empty subset"):
        camera_weights(2, [2])
    with pytest.raises(ValueError, match="non-empty subset"):
        camera_weights(2, [])


def test_scripted_module_matches_python():
    fd = FeatureDistance(2, cameras=[0])
    scripted = torch.jit.script(fd)
    z1, z2 = torch.randn(3, 2, 4, 8), torch.randn(3, 2, 4, 8)
    assert torch.allclose(scripted(z1, z2), fd(z1, z2))
    assert torch.allclose(scripted(z1, z2, camera_weights(2, [1])), fd(z1, z2, camera_weights(2, [1])))


def test_per_episode_fast_path_equals_the_module_on_stored_features(tmp_path):
    events = fx.build(tmp_path / "events", fx.episodes_spec(n_static=2, n_dynamic=2))
    store = EventStore(events)
    pairs = load_pairs(store, [0, 2, 3], anchor_stride=3)
    ms = pair_camera_ms(store, pairs)
    za = gather_features(store, pairs["episode_index"], pairs["anchor_frame"])
    zn = gather_features(store, pairs["episode_index"], pairs["current_frame"])
    for cams in ([0], [1], [0, 1]):
        want = FeatureDistance(2, cams)(za, zn).double().numpy()
        np.testing.assert_allclose(scores_from_ms(ms, cams), want, rtol=1e-4, atol=1e-6)


def test_camera_choice_by_auroc_and_fixed(tmp_path):
    names = ["observation.images.front", "observation.images.wrist"]
    subsets = camera_subsets(names)
    assert subsets == {"front": [0], "wrist": [1], "all": [0, 1]}
    assert list(camera_subsets(["a", "b", "c"])) == ["a", "b", "c", "a+b", "a+c", "b+c", "all"]
    assert choose_cameras({"front": 0.9, "wrist": 0.4, "all": 0.6}, None, subsets) == "front"
    assert choose_cameras({"front": 0.7, "wrist": 0.7, "all": 0.7}, None, subsets) == "front"  # ties: first
    assert choose_cameras({"front": float("nan"), "wrist": 0.6, "all": 0.4}, None, subsets) == "wrist"
    assert choose_cameras({}, ["observation.images.wrist"], subsets) == "wrist"
    assert choose_cameras({}, ["all"], subsets) == "all"
    with pytest.raises(ValueError, match="featdist.cameras"):
        choose_cameras({}, ["top"], subsets)
    # on the planted signal (a position jump in every camera) the distance separates the pairs
    eps = fx.episodes_spec(n_static=2, n_dynamic=3)
    store = EventStore(fx.build(tmp_path / "events", eps))
    pairs = load_pairs(store, [e["episode_index"] for e in eps])
    positives = event_pair_mask(pairs, store.episodes, fx.REACT)
    aurocs = subset_aurocs(pair_camera_ms(store, pairs), positives, pairs["condition"] == "static", subsets)
    assert set(aurocs) == {"front", "wrist", "all"} and min(aurocs.values()) > 0.9
