"""What moving from lerobot 0.6.1 to 0.7 changed at the adapter's boundary, one test per change.

* ``PI05Config.dtype`` is a torch dtype (eventvla keeps the string in its configs and artifacts);
* in eval mode all cameras go through one vision call, so the projector hook sees (n_cams*B, ...);
* saving processors writes ``<ckpt>/tokenizer/``, where the adapter keeps its own tokenizer;
* padded steps (``action_is_pad``) are left out of the loss, so the training batch must carry them;
* a checkpoint written under lerobot 0.6.1 still loads and gives the actions it gave there.
"""

import filecmp
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_helpers import FEATURES, frames, synthetic_stats

from eventvla.errors import InputError
from eventvla.policy.adapter import build_policy, camera_features, load_policy, save_policy, torch_dtype
from eventvla.policy.data import batch_for_policy
from eventvla.policy.tokenizer import shipped_tokenizer_dir
from eventvla.policy.variants import PolicyConfig

DATA = Path(__file__).resolve().parent / "data"


def test_dtype_names_become_torch_dtypes_and_others_fail():
    assert torch_dtype("float32") is torch.float32 and torch_dtype("bfloat16") is torch.bfloat16
    assert torch_dtype(torch.bfloat16) is torch.bfloat16
    with pytest.raises(InputError, match=r"policy.dtype='fp16'.*bfloat16"):
        torch_dtype("fp16")


def test_camera_features_accepts_the_batched_and_the_per_camera_hook():
    b, n, t, w = 3, 2, 16, 8
    per_cam = [torch.randn(b, t, w) for _ in range(n)]
    batched = [torch.cat(per_cam, dim=0)]  # lerobot 0.7 eval: cameras concatenated camera-major
    assert torch.equal(camera_features(batched, n, b), torch.stack(per_cam, dim=1))
    assert torch.equal(camera_features(per_cam, n, b), torch.stack(per_cam, dim=1))
    with pytest.raises(RuntimeError, match="vision hook saw"):
        camera_features([torch.randn(5, t, w)], n, b)


def test_features_agree_with_the_encoder_in_the_policys_precision():
    # bf16 weights: lerobot keeps the vision tower and projector in float32 (and autocasts them only
    # on CUDA, checked by the gpu benchmark); on the CPU the encoder must match the hook exactly.
    torch.manual_seed(0)
    p = build_policy(PolicyConfig(device="cpu", dtype="bfloat16", num_inference_steps=2), FEATURES,
                     synthetic_stats(), seed=0)
    assert p.config.dtype is torch.bfloat16
    fs = frames(2, seed=3)
    out = p.predict_chunk(p.make_batch(fs), p.flow_noise([0, 1]))
    images = torch.stack([torch.stack([f[c] for c in p.cameras]) for f in fs])
    with torch.no_grad():
        direct = p.vision_encoder()(images)
    assert out.features.shape == (2, *p.feature_shape)
    assert (direct - out.features).abs().max() < 1e-5


def test_checkpoint_tokenizer_is_the_adapters_and_lerobots_processor_reads_it(tiny_policy, tmp_path):
    from lerobot.processor import PolicyProcessorPipeline

    ckpt = save_policy(tiny_policy, tmp_path / "ckpt")
    for f in shipped_tokenizer_dir().iterdir():
        assert filecmp.cmp(f, ckpt / "tokenizer" / f.name, shallow=False), f.name
    pre = json.loads((ckpt / "policy_preprocessor.json").read_text())
    names = [s["config"].get("tokenizer_name") for s in pre["steps"] if "tokenizer_name" in s.get("config", {})]
    assert names == ["tokenizer"]  # relative: the checkpoint folder moves with its tokenizer
    lerobot_pre = PolicyProcessorPipeline.from_pretrained(str(ckpt), config_filename="policy_preprocessor.json")
    assert lerobot_pre is not None
    reloaded = load_policy(ckpt, device="cpu")
    a = reloaded.make_batch(frames(1, seed=2)).inputs["observation.language.tokens"]
    b = tiny_policy.make_batch(frames(1, seed=2)).inputs["observation.language.tokens"]
    assert torch.equal(a, b)


def test_padded_steps_reach_the_loss(tiny_policy):
    p = tiny_policy
    fs = frames(2, seed=7)
    raw = {c: torch.stack([f[c] for f in fs]) for c in p.cameras}
    raw["observation.state"] = torch.stack([f["observation.state"] for f in fs])
    raw["task"] = [f["task"] for f in fs]
    raw["action"] = torch.randn(2, p.chunk_size, p.action_dim) * 0.05
    pad = torch.zeros(2, p.chunk_size, dtype=torch.bool)
    pad[:, 10:] = True
    raw["action_is_pad"] = pad
    kept = batch_for_policy(raw, p.cameras)
    assert torch.equal(kept["action_is_pad"], pad)

    def loss(batch):
        torch.manual_seed(0)  # the same flow noise and time for both
        p.policy.train()
        try:
            return float(p.policy(p.preprocess(dict(batch)))[0].detach())
        finally:
            p.policy.eval()

    without = {k: v for k, v in kept.items() if k != "action_is_pad"}
    assert loss(kept) != pytest.approx(loss(without), rel=1e-6)


def test_a_lerobot_061_checkpoint_loads_and_gives_its_actions():
    # Written by `eventvla train-base` under lerobot 0.6.1 / transformers 5.5.4; the expected chunk,
    # features and tokens were computed there from the same inputs.
    expected = np.load(DATA / "pi05_tiny_lerobot061_expected.npz")
    p = load_policy(DATA / "pi05_tiny_lerobot061", expect_variant="tiny", device="cpu")
    assert p.config.dtype is torch.float32
    g = torch.Generator().manual_seed(3)
    fs = []
    for _ in range(2):
        f = {c: torch.rand(3, *p.config.input_features[c].shape[1:], generator=g) for c in p.cameras}
        f["observation.state"] = torch.rand(p.state_dim, generator=g).numpy()
        f["task"] = "pick up the cube"
        fs.append(f)
    batch = p.make_batch(fs)
    out = p.predict_chunk(batch, p.flow_noise([1, 2]))
    np.testing.assert_array_equal(batch.inputs["observation.language.tokens"].numpy(), expected["tokens"])
    np.testing.assert_allclose(out.actions.numpy(), expected["actions"], atol=1e-6)
    np.testing.assert_allclose(out.features.numpy(), expected["features"], atol=1e-6)


@pytest.mark.gpu
def test_cuda_bf16_features_stay_close_to_the_float32_bundle_encoder():
    # lerobot 0.7 runs the vision tower under bf16 autocast on CUDA when the policy is bf16 (eval
    # only); the bundle's encoder is a float32 copy without autocast. The policy's anchor features
    # and the bundle's current features then differ by bf16 rounding: bounded here, measured by
    # benchmarks/policy_pi05_gpu.py on the full model. (Not yet run: no GPU in the session that wrote it.)
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    p = build_policy(PolicyConfig(device="cuda", dtype="bfloat16", num_inference_steps=2), FEATURES,
                     synthetic_stats(), seed=0)
    fs = frames(4, seed=3)
    out = p.predict_chunk(p.make_batch(fs), p.flow_noise(range(4)))
    images = torch.stack([torch.stack([f[c] for c in p.cameras]) for f in fs]).cuda()
    with torch.no_grad():
        direct = p.vision_encoder()(images).float().cpu()
    relative = float((direct - out.features).norm() / direct.norm())
    print(f"relative feature difference, bf16 autocast vs float32 encoder: {relative:.2e}")
    assert relative < 0.05
