"""The SDPA route of the adapter: the same chunks, losses and gradients as lerobot's eager attention."""

import pytest
import torch
import transformers.models.gemma.modeling_gemma as hf_gemma
from policy_helpers import frames

from eventvla.policy.adapter.attention import attention_of, resolve_attention, use_attention


@pytest.fixture()
def policy_batch(tiny_policy):
    # a prompt shorter than tokenizer_max_length: the padded tokens make pi05's masks non-trivial
    batch = tiny_policy.make_batch(frames(3, seed=4))
    yield tiny_policy, batch
    use_attention(tiny_policy.policy, resolve_attention(tiny_policy.pcfg.attention, tiny_policy.pcfg.dtype))


def _count_calls(monkeypatch, module, name):
    calls = {"n": 0}
    original = getattr(module, name)

    def counted(*args, **kwargs):
        calls["n"] += 1
        return original(*args, **kwargs)

    monkeypatch.setattr(module, name, counted)
    return calls


def test_auto_is_sdpa_in_float32_only():
    assert resolve_attention("auto", "float32") == "sdpa"
    assert resolve_attention("auto", "bfloat16") == "eager"
    assert resolve_attention("eager", "float32") == "eager"
    with pytest.raises(ValueError, match="policy.attention='flash'"):
        resolve_attention("flash", "float32")


def test_the_tiny_preset_runs_sdpa(tiny_policy):
    assert attention_of(tiny_policy.policy) == "sdpa"


def test_chunks_equal_eager_within_1e5(policy_batch, monkeypatch):
    handle, batch = policy_batch
    noise = handle.flow_noise([3, 5, 7])
    handle.policy.eval()
    use_attention(handle.policy, "eager")
    eager_calls = _count_calls(monkeypatch, hf_gemma, "eager_attention_forward")
    with torch.no_grad():
        eager = handle.predict_chunk(batch, noise)
    assert eager_calls["n"] > 0  # lerobot's own path: the prefix and every flow step run eager
    use_attention(handle.policy, "sdpa")
    eager_calls["n"] = 0
    sdpa_calls = _count_calls(monkeypatch, torch.nn.functional, "scaled_dot_product_attention")
    with torch.no_grad():
        fused = handle.predict_chunk(batch, noise)
    assert eager_calls["n"] == 0 and sdpa_calls["n"] > 0
    assert not torch.equal(eager.actions, fused.actions)  # another kernel ran ...
    torch.testing.assert_close(fused.actions, eager.actions, atol=1e-5, rtol=0)  # ... with the same result
    torch.testing.assert_close(fused.features, eager.features, atol=1e-5, rtol=0)


def test_training_loss_and_gradients_equal_eager_within_1e5(policy_batch):
    handle, _ = policy_batch
    raw = {k: torch.stack([f[k] for f in frames(2, seed=9)]) for k in frames(1)[0] if k != "task"}
    raw["task"] = ["pick the cube"] * 2
    raw["action"] = torch.rand(2, handle.pcfg.chunk_size, 4) * 0.2 - 0.1
    raw["action_is_pad"] = torch.zeros(2, handle.pcfg.chunk_size, dtype=torch.bool)
    batch = handle.preprocess(raw)
    handle.policy.train()
    results = {}
    try:
        for kind in ("eager", "sdpa"):
            use_attention(handle.policy, kind)
            handle.policy.zero_grad(set_to_none=True)
            torch.manual_seed(0)  # pi05 draws its flow noise and time inside forward
            loss, _ = handle.policy(batch)
            loss.backward()
            grads = {n: p.grad.clone() for n, p in handle.policy.named_parameters() if p.grad is not None}
            results[kind] = (loss.detach(), grads)
    finally:
        handle.policy.zero_grad(set_to_none=True)
        handle.policy.eval()
    torch.testing.assert_close(results["sdpa"][0], results["eager"][0], atol=1e-5, rtol=0)
    assert results["eager"][1].keys() == results["sdpa"][1].keys() and results["eager"][1]
    for name, grad in results["eager"][1].items():
        torch.testing.assert_close(results["sdpa"][1][name], grad, atol=1e-5, rtol=1e-4, msg=name)


def test_eager_restores_lerobots_numerics_bit_for_bit(policy_batch):
    handle, batch = policy_batch
    noise = handle.flow_noise([1, 2, 3])
    handle.policy.eval()
    use_attention(handle.policy, "eager")
    with torch.no_grad():
        first = handle.predict_chunk(batch, noise).actions
    use_attention(handle.policy, "sdpa")
    use_attention(handle.policy, "sdpa")  # idempotent
    use_attention(handle.policy, "eager")
    with torch.no_grad():
        again = handle.predict_chunk(batch, noise).actions
    assert attention_of(handle.policy) == "eager"
    assert torch.equal(first, again)
