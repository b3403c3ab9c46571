"""Fixtures of the policy tests: a tiny pi05 built from synthetic features and stats (no dataset)."""

import pytest
import torch
from policy_helpers import FEATURES, synthetic_stats


@pytest.fixture(scope="session")
def tiny_policy():
    from eventvla.policy.adapter import build_policy
    from eventvla.policy.variants import PolicyConfig

    torch.set_num_threads(2)
    return build_policy(PolicyConfig(device="cpu"), FEATURES, synthetic_stats(), seed=0)
