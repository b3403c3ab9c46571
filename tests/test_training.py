"""The training spine: the schedule both loops use, the pickle-free training state."""

import random

import numpy as np
import pytest
import torch

from eventvla.errors import InputError
from eventvla.training import (
    STATE_JSON,
    STATE_TENSORS,
    load_training_state,
    save_training_state,
    warmup_cosine,
)


def test_warmup_cosine_golden_values():
    f = warmup_cosine(warmup_steps=4, total_steps=14, final_ratio=0.1)
    assert [f(s) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert f(9) == pytest.approx(0.1 + 0.9 * 0.5)  # halfway through the decay
    assert f(14) == pytest.approx(0.1) and f(100) == pytest.approx(0.1)


def _model_and_optim(seed=0):
    torch.manual_seed(seed)
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(model.parameters(), lr=0.1)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, warmup_cosine(2, 10, 0.1))
    return model, opt, sched


def _step(model, opt, sched):
    loss = model(torch.randn(4, 3)).pow(2).sum()
    opt.zero_grad()
    loss.backward()
    opt.step()
    sched.step()


def test_a_resumed_run_continues_exactly_as_an_uninterrupted_one(tmp_path):
    model, opt, sched = _model_and_optim()
    for _ in range(3):
        _step(model, opt, sched)
    weights = {k: v.clone() for k, v in model.state_dict().items()}
    save_training_state(tmp_path, opt, sched, {"step": 3})
    assert {p.name for p in tmp_path.iterdir()} == {STATE_TENSORS, STATE_JSON}
    _step(model, opt, sched)  # the uninterrupted run's next step (its batch drawn from the torch RNG)
    expected = {k: v.clone() for k, v in model.state_dict().items()}
    draws = (random.random(), float(np.random.rand()), float(torch.rand(1)))

    model2, opt2, sched2 = _model_and_optim(seed=5)  # other weights, fresh optimizer and RNGs
    model2.load_state_dict(weights)
    random.seed(9)
    np.random.seed(9)
    assert load_training_state(tmp_path, opt2, sched2) == {"step": 3}
    _step(model2, opt2, sched2)
    assert sched2.last_epoch == 4 and opt2.param_groups[0]["lr"] == opt.param_groups[0]["lr"]
    for k, v in model2.state_dict().items():
        assert torch.equal(v, expected[k]), k
    assert (random.random(), float(np.random.rand()), float(torch.rand(1))) == draws  # every RNG restored


def test_a_training_state_that_is_not_ours_is_refused_with_the_folder_named(tmp_path):
    (tmp_path / STATE_TENSORS).write_bytes(b"\x80\x04not safetensors")
    (tmp_path / STATE_JSON).write_text("{}")
    _, opt, sched = _model_and_optim()
    with pytest.raises(InputError, match=f"{tmp_path}: not an eventvla training state"):
        load_training_state(tmp_path, opt, sched)
