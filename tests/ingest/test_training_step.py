"""An imported dataset trains a lerobot policy: one optimisation step of a tiny ACT through lerobot's
own factory, processors and DataLoader (action chunks via delta_timestamps)."""

import torch

from eventvla.ingest import import_logs


def test_one_act_training_step_on_an_imported_dataset(make_log, cfg_for, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    import_logs(cfg_for([make_log(f"pick_place/dynamic/ep{s:06d}.mcap", seed=s, duration_s=1.0) for s in (1, 2)]))
    root = tmp_path / "dataset"
    torch.manual_seed(0)
    meta = LeRobotDatasetMetadata("eventvla/dataset", root=root)
    cfg = ACTConfig(chunk_size=5, n_action_steps=5, dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1,
                    n_decoder_layers=1, pretrained_backbone_weights=None, use_vae=False, device="cpu")
    policy = make_policy(cfg, ds_meta=meta)
    assert set(cfg.input_features) == {"observation.images.front", "observation.images.wrist", "observation.state"}
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    ds = LeRobotDataset("eventvla/dataset", root=root, delta_timestamps={"action": [i / 30 for i in range(5)]})
    batch = pre(next(iter(torch.utils.data.DataLoader(ds, batch_size=4, shuffle=True))))
    opt = torch.optim.AdamW(policy.parameters(), 1e-3)
    before = [p.detach().clone() for p in policy.parameters() if p.requires_grad]
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss)
    loss.backward()
    opt.step()
    after = [p for p in policy.parameters() if p.requires_grad]
    assert any(not torch.equal(a, b) for a, b in zip(after, before, strict=True))
