"""The policy adapter on a real tiny lerobot pi05: shapes, features hook, encoder, save/load, RTC."""

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_helpers import frames

from eventvla.policy.adapter import PolicyCheckpointError, load_policy, read_metadata, save_policy

HERE = Path(__file__).resolve().parent


def test_predict_chunk_shapes_and_feature_hook(tiny_policy):
    p = tiny_policy
    assert (p.variant, p.chunk_size, p.action_dim, p.max_action_dim) == ("tiny", 50, 4, 32)
    assert p.cameras == ("observation.images.front", "observation.images.wrist")
    out = p.predict_chunk(p.make_batch(frames(3)), p.flow_noise([1, 2, 3]))
    assert out.actions.shape == (3, 50, 4)
    assert out.actions_model.shape == (3, 50, 32)
    assert out.features.shape == (3, *p.feature_shape) == (3, 2, 16, 64)
    assert torch.isfinite(out.actions).all()


def test_same_noise_same_chunk_other_noise_other_chunk(tiny_policy):
    p = tiny_policy
    batch = p.make_batch(frames(2))
    assert torch.equal(p.flow_noise([7, 8]), p.flow_noise([7, 8]))
    a = p.predict_chunk(batch, p.flow_noise([7, 8])).actions
    b = p.predict_chunk(batch, p.flow_noise([7, 8])).actions
    c = p.predict_chunk(batch, p.flow_noise([9, 10])).actions
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_noise_scale_scales_the_flow_noise_and_zero_makes_sampling_deterministic(tiny_policy):
    p = copy.copy(tiny_policy)  # the session fixture keeps pi05's standard sampling
    assert tiny_policy.noise_scale == 1.0
    unit = p.flow_noise([7, 8])
    p.noise_scale = 0.5
    assert torch.allclose(p.flow_noise([7, 8]), 0.5 * unit)
    p.noise_scale = 0.0
    batch = p.make_batch(frames(2))
    a = p.predict_chunk(batch, p.flow_noise([7, 8])).actions
    b = p.predict_chunk(batch, p.flow_noise([9, 10])).actions
    assert torch.equal(a, b)  # every seed: the one flow from zero noise
    assert not torch.allclose(a, tiny_policy.predict_chunk(batch, unit).actions)
    assert tiny_policy.noise_scale == 1.0 and p.rtc().noise_scale == 0.0  # the RTC twin samples alike


def test_post_processing_uses_the_batchs_own_state(tiny_policy):
    # Relative actions: the chunk is offset by the state of the batch it was predicted from, even when
    # another batch was pre-processed in between (lerobot's processors cache the last state).
    p = tiny_policy
    first, other = p.make_batch(frames(2, seed=1)), None
    alone = p.predict_chunk(first, p.flow_noise([1, 2])).actions
    other = p.make_batch(frames(2, seed=2))
    again = p.predict_chunk(first, p.flow_noise([1, 2])).actions
    assert other.size == 2 and torch.equal(alone, again)


@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")  # constant shape tests inside SigLIP, expected
def test_vision_encoder_matches_hooked_features_and_traces(tiny_policy):
    p = tiny_policy
    fs = frames(3, seed=4)
    out = p.predict_chunk(p.make_batch(fs), p.flow_noise([0, 1, 2]))
    images = torch.stack([torch.stack([f[c] for c in p.cameras]) for f in fs])
    enc = p.vision_encoder()
    with torch.no_grad():
        direct = enc(images)
        traced = torch.jit.trace(enc, images)
        other = torch.rand(2, 2, 3, 64, 64)
        assert torch.allclose(traced(other), enc(other), atol=1e-5)
    assert (direct - out.features).abs().max() < 1e-5
    assert (traced(images) - out.features).abs().max() < 1e-5


def test_normalize_actions_maps_quantiles_to_unit_range(tiny_policy):
    s = tiny_policy.stats["action_absolute"]
    both = torch.stack([s["q01"], s["q99"]])
    np.testing.assert_allclose(tiny_policy.normalize_actions(both).numpy(), [[-1] * 4, [1] * 4], atol=1e-6)
    np.testing.assert_allclose(tiny_policy.normalize_actions(both.numpy()), [[-1] * 4, [1] * 4], atol=1e-6)


def test_rtc_twin_follows_the_leftover_and_leaves_the_plain_policy_alone(tiny_policy):
    p = tiny_policy
    batch = p.make_batch(frames(1, seed=5))
    first = p.predict_chunk(batch, p.flow_noise([0]))
    leftover, d = first.actions_model[0, 20:], 4
    plain_before = p.predict_chunk(batch, p.flow_noise([1])).actions_model
    guided = p.rtc(execution_horizon=10).predict_chunk(batch, p.flow_noise([1]), inference_delay=d,
                                                       prev_chunk_left_over=leftover).actions_model
    plain_after = p.predict_chunk(batch, p.flow_noise([1])).actions_model
    err_guided = (guided[0, :d, :4] - leftover[:d, :4]).abs().mean()
    err_plain = (plain_before[0, :d, :4] - leftover[:d, :4]).abs().mean()
    assert err_guided < 0.1 * err_plain
    assert torch.equal(plain_before, plain_after)
    with pytest.raises(ValueError, match="rtc"):
        p.predict_chunk(batch, p.flow_noise([1]), inference_delay=d, prev_chunk_left_over=leftover)


@pytest.mark.slow  # a second interpreter importing lerobot (20 s); the fast suite round-trips in-process and lerobot-rollout loads in a fresh one
def test_save_load_round_trip_in_a_fresh_process(tiny_policy, tmp_path):
    p = tiny_policy
    save_policy(p, tmp_path / "ckpt")
    meta = read_metadata(tmp_path / "ckpt")
    assert meta["variant"] == "tiny" and meta["sizes"]["vlm"]["width"] == 64 and meta["kind"] == "full"
    assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["paligemma_variant"] == "gemma_2b"
    expected = p.predict_chunk(p.make_batch(frames(2, seed=6)), p.flow_noise([3, 4])).actions
    torch.save(expected, tmp_path / "expected.pt")
    code = (
        f"import torch, sys; sys.path.insert(0, r'{HERE}');"
        "from eventvla.policy.adapter import load_policy; from policy_helpers import frames;"
        f"p = load_policy(r'{tmp_path / 'ckpt'}', expect_variant='tiny', device='cpu');"
        "a = p.predict_chunk(p.make_batch(frames(2, seed=6)), p.flow_noise([3, 4])).actions;"
        f"e = torch.load(r'{tmp_path / 'expected.pt'}');"
        "print('MAXDIFF', float((a - e).abs().max()), sum(x.numel() for x in p.policy.parameters()))")
    env = {"HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "OMP_NUM_THREADS": "2", "PATH": "/usr/bin:/bin"}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    line = [ln for ln in res.stdout.splitlines() if ln.startswith("MAXDIFF")]
    assert line, res.stderr[-2000:]
    diff, n_params = line[0].split()[1:]
    assert float(diff) == 0.0
    assert int(n_params) == p.num_parameters() < 1_000_000  # the tiny sizes, not the 4 B stock ones


def test_variant_mismatch_and_foreign_directories_fail_clearly(tiny_policy, tmp_path):
    save_policy(tiny_policy, tmp_path / "ckpt")
    with pytest.raises(PolicyCheckpointError, match="variant is 'tiny', expected 'pi05'"):
        load_policy(tmp_path / "ckpt", expect_variant="pi05")
    tiny_policy.policy.save_pretrained(str(tmp_path / "plain"))  # lerobot's files only
    with pytest.raises(PolicyCheckpointError, match="not an eventvla policy checkpoint"):
        load_policy(tmp_path / "plain")
    meta = json.loads((tmp_path / "ckpt" / "eventvla.json").read_text())
    meta["sizes"]["vlm"]["width"] = 128  # sizes that do not fit the weights
    (tmp_path / "ckpt" / "eventvla.json").write_text(json.dumps(meta))
    with pytest.raises(PolicyCheckpointError, match="does not fit"):
        load_policy(tmp_path / "ckpt")


def test_shipped_tokenizer_is_the_deterministic_build_and_fits_the_vocabulary(tmp_path):
    from transformers import AutoTokenizer

    from eventvla.policy.tokenizer import build_tiny_tokenizer, shipped_tokenizer_dir
    from eventvla.policy.variants import get_variant

    built = build_tiny_tokenizer(tmp_path / "tok")
    shipped = shipped_tokenizer_dir()
    assert (built / "tokenizer.json").read_text() == (shipped / "tokenizer.json").read_text()
    tok = AutoTokenizer.from_pretrained(str(shipped))
    ids = tok("Task: put the red cube on the moving plate, State: 0 255 17 -1;\nAction: ")["input_ids"]
    assert max(ids) < len(tok) < get_variant("tiny").vocab_size


def test_small_variant_doubles_the_widths_and_round_trips(tmp_path):
    """``small``: tiny's architecture with every width doubled, the shipped tokenizer, saved and loaded
    with its own sizes."""
    from policy_helpers import FEATURES, synthetic_stats

    from eventvla.policy.adapter import build_policy
    from eventvla.policy.variants import PolicyConfig, get_variant

    tiny, small = get_variant("tiny"), get_variant("small")
    assert (small.vlm.width, small.expert.width, small.vision.hidden_size) == (
        2 * tiny.vlm.width, 2 * tiny.expert.width, 2 * tiny.vision.hidden_size)
    small.validate()
    p = build_policy(PolicyConfig(variant="small", device="cpu"), FEATURES, synthetic_stats(), seed=0)
    assert p.tokenizer_dir is not None and 1_000_000 < p.num_parameters() < 3_000_000
    out = p.predict_chunk(p.make_batch(frames(2)), p.flow_noise([1, 2]))
    assert out.actions.shape == (2, 50, 4) and out.features.shape == (2, 2, 16, 128)
    save_policy(p, tmp_path / "ckpt")
    back = load_policy(tmp_path / "ckpt", expect_variant="small", device="cpu")
    again = back.predict_chunk(back.make_batch(frames(2)), back.flow_noise([1, 2]))
    assert torch.equal(out.actions, again.actions)
    with pytest.raises(PolicyCheckpointError, match="variant is 'small', expected 'tiny'"):
        load_policy(tmp_path / "ckpt", expect_variant="tiny")
