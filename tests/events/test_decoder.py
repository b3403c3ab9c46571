"""The event decoder: shapes, scripting, pooling, config errors, save/load, and learning a planted signal."""

import json

import numpy as np
import pytest
import torch
from safetensors import safe_open

from eventvla.events.decoder import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    DecoderConfig,
    EventDecoder,
    load_decoder,
    save_decoder,
)
from eventvla.events.metrics import spearman
from eventvla.events.train import log_target, loss_fn

TINY = dict(n_cams=2, tokens=16, width=12, d_model=32, n_heads=2, n_layers=1, score_scale=0.05)


def _inputs(b=5, cfg=TINY, seed=0):
    g = torch.Generator().manual_seed(seed)
    shape = (b, cfg["n_cams"], cfg["tokens"], cfg["width"])
    return torch.randn(shape, generator=g), torch.randn(shape, generator=g)


@pytest.mark.parametrize("variant", [dict(pool_grid=2, pooling="cls"), dict(pool_grid=0, pooling="mean"),
                                     dict(pool_grid=4, with_difference=False), dict(pool_grid=2, cameras=[1])])
def test_scores_are_nonnegative_and_scripted_equals_eager(variant):
    torch.manual_seed(0)
    model = EventDecoder(DecoderConfig(**TINY, **variant)).eval()
    za, zn = _inputs()
    scripted = torch.jit.script(model)
    with torch.no_grad():
        eager, script = model(za, zn), scripted(za, zn)
    assert eager.shape == (5,) and eager.dtype == torch.float32
    assert (eager >= 0).all()
    torch.testing.assert_close(script, eager, rtol=0, atol=1e-6)
    # float16 inputs (what the shards store) are accepted and give the float32 result of the same values.
    with torch.no_grad():
        half = model(za.half(), zn.half())
        torch.testing.assert_close(half, model(za.half().float(), zn.half().float()))


def test_pooling_averages_each_camera_grid():
    model = EventDecoder(DecoderConfig(**{**TINY, "tokens": 16}, pool_grid=2))
    z = torch.arange(2 * 2 * 16 * 12, dtype=torch.float32).reshape(2, 2, 16, 12)
    pooled = model._pool(z)
    assert pooled.shape == (2, 2, 4, 12)
    grid = z.reshape(2, 2, 4, 4, 12)
    top_left = grid[:, :, :2, :2].mean(dim=(2, 3))  # tokens (0,0),(0,1),(1,0),(1,1) of the 4 x 4 grid
    torch.testing.assert_close(pooled[:, :, 0], top_left)
    # A grid already no larger than pool_grid is left as it is.
    assert DecoderConfig(**TINY, pool_grid=4).tokens_per_camera == 16


@pytest.mark.parametrize("change, match", [(dict(tokens=15, pool_grid=2), "square token grid"),
                                           (dict(n_heads=3), "divisible"),
                                           (dict(width=0), "decoder.width"),
                                           (dict(pooling="max"), "pooling"),
                                           (dict(score_scale=0.0), "score_scale"),
                                           (dict(cameras=[2]), "decoder.cameras"),
                                           (dict(cameras=[0, 0]), "decoder.cameras")])
def test_bad_config_names_the_field(change, match):
    with pytest.raises(ValueError, match=match):
        EventDecoder(DecoderConfig(**{**TINY, **change}))


def test_camera_subset_reads_only_those_cameras_and_round_trips(tmp_path):
    torch.manual_seed(0)
    cfg = DecoderConfig(**TINY, pool_grid=2, cameras=[0])
    model = EventDecoder(cfg).eval()
    za, zn = _inputs()
    other_a, other_n = za.clone(), zn.clone()
    other_a[:, 1], other_n[:, 1] = torch.randn_like(za[:, 1]), torch.randn_like(zn[:, 1])
    with torch.no_grad():
        score = model(za, zn)
        torch.testing.assert_close(model(other_a, other_n), score, rtol=0, atol=0)  # camera 1 unread
        other_a[:, 0] = torch.randn_like(za[:, 0])  # (a constant shift would vanish in the input LayerNorm)
        assert not torch.allclose(model(other_a, other_n), score)
    assert model.camera_emb.shape[1] == 1 and "camera_index" not in model.state_dict()
    save_decoder(model, cfg, tmp_path / "d")
    loaded, loaded_cfg, _ = load_decoder(tmp_path / "d")
    assert loaded_cfg.cameras == [0]
    with torch.no_grad():
        torch.testing.assert_close(loaded(za, zn), score)


def test_wrong_input_shape_is_refused():
    model = EventDecoder(DecoderConfig(**TINY))
    za, zn = _inputs()
    with pytest.raises(ValueError, match="n_cams, tokens, width"):
        model(za[:, :1], zn[:, :1])


def test_save_load_round_trip_without_pickles(tmp_path):
    torch.manual_seed(1)
    cfg = DecoderConfig(**TINY, pool_grid=2)
    model = EventDecoder(cfg).eval()
    save_decoder(model, cfg, tmp_path, metadata={"score_scale": 0.05, "note": "test"})
    loaded, loaded_cfg, meta = load_decoder(tmp_path)
    assert loaded_cfg == cfg and meta["note"] == "test"
    za, zn = _inputs()
    with torch.no_grad():
        torch.testing.assert_close(loaded(za, zn), model(za, zn), rtol=0, atol=0)
    doc = json.loads((tmp_path / CONFIG_FILE).read_text())
    assert doc["config"]["pool_grid"] == 2
    with safe_open(str(tmp_path / WEIGHTS_FILE), "pt") as f:
        assert set(f.keys()) == set(model.state_dict())


def test_load_reports_missing_files_and_bad_config(tmp_path):
    with pytest.raises(FileNotFoundError, match=CONFIG_FILE):
        load_decoder(tmp_path)
    cfg = DecoderConfig(**TINY)
    save_decoder(EventDecoder(cfg), cfg, tmp_path)
    doc = json.loads((tmp_path / CONFIG_FILE).read_text())
    doc["config"]["d_modle"] = 3
    (tmp_path / CONFIG_FILE).write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="d_modle"):
        load_decoder(tmp_path)


def _planted(n, g):
    """Score = (change of channel 0)^2; every other channel changes by as much, as a distractor."""
    za = torch.randn(n, 2, 4, 8, generator=g)
    a = torch.randn(n, generator=g)
    delta = torch.randn(n, 2, 4, 8, generator=g)
    delta[..., 0] = a[:, None, None]
    return za, za + delta, a**2 + 0.01


def test_learns_a_planted_feature_difference_signal():
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    scale = 0.1
    model = EventDecoder(DecoderConfig(n_cams=2, tokens=4, width=8, pool_grid=0, d_model=32, n_heads=2,
                                       n_layers=1, score_scale=scale))
    va, vn, vy = _planted(512, g)

    def held_out_rho():
        model.eval()
        with torch.no_grad():
            return spearman(model(va, vn).numpy(), vy.numpy())

    before = held_out_rho()
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    for _ in range(150):
        za, zn, y = _planted(64, g)
        model.train()
        loss = loss_fn(model.forward_log(za, zn), log_target(y, scale), "huber", 1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = held_out_rho()
    assert abs(before) < 0.3, before  # the distractor channels hide the signal from a random decoder
    assert after > 0.85, after
    assert np.isfinite(after)
