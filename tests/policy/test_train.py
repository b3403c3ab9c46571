"""train-base and finetune on a real tiny LeRobotDataset: loss, resume, episode set, offline reload."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from eventvla.config import load_config
from eventvla.episodes import read_episode_infos
from eventvla.policy.adapter import load_policy
from eventvla.policy.train import TrainConfig, TrainError, train

HERE = Path(__file__).resolve().parent
FAST = ["policy.device=cpu", "batch_size=4", "log_every=1", "num_workers=0"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from eventvla.policy.synthetic import make_synthetic_dataset

    torch.set_num_threads(2)
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "dataset", n_static=4, n_dynamic=2, frames=52)


def _metrics(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    """A base trained 8 steps, then a LoRA fine-tune stopped after 2 of its 4 steps and resumed (the
    module's tests read the one run; building it is most of their time)."""
    tmp_path = tmp_path_factory.mktemp("trained")
    base = tmp_path / "base"
    train(load_config("train_base", TrainConfig, [
        *FAST, f"dataset_dir={dataset}", f"output_dir={base}", "steps=8", "checkpoint_every=4",
        "optim.lr=3e-3", "optim.warmup_steps=1", "augment.shift_px=2"]))
    run = tmp_path / "finetune"
    args = [*FAST, f"dataset_dir={dataset}", f"output_dir={run}", f"init_from={base}", "steps=4",
            "checkpoint_every=2", "heldout_episodes=1", "lora.r=4", "lora.alpha=8"]
    stopped = train(load_config("finetune", TrainConfig, [*args, "max_steps_per_run=2"]))
    resumed_from = json.loads((run / "checkpoints" / "last.json").read_text())["step"]
    final = train(load_config("finetune", TrainConfig, args))
    return {"base": base, "run": run, "final": final, "stopped": stopped, "resumed_from": resumed_from}


def test_train_base_loss_goes_down_then_finetune_resumes(trained, dataset):
    base, run, final = trained["base"], trained["run"], trained["final"]
    losses = [m["loss"] for m in _metrics(base)]
    assert len(losses) == 8
    assert sum(losses[-2:]) < sum(losses[:2])
    assert (base / "_SUCCESS").is_file() and (base / "final" / "eventvla.json").is_file()

    assert trained["stopped"].name == "step_00000002" and trained["resumed_from"] == 2
    meta = json.loads((final / "eventvla.json").read_text())
    # the fine-tune trains in the base's normalisation (same state/action spaces): stats kept
    assert meta["normalization"] == "base" and meta["training"]["normalization"] == "base"
    assert (final / "stats.json").read_text() == (base / "final" / "stats.json").read_text()
    assert json.loads((base / "final" / "eventvla.json").read_text())["training"]["augment"] == {"shift_px": 2}
    assert meta["training"]["resumed_from_step"] == 2
    assert [m["step"] for m in _metrics(run)] == [1, 2, 3, 4]
    assert meta["kind"] == "lora" and (final / "adapter_model.safetensors").is_file()
    assert 0 < meta["training"]["trainable_parameters"] < meta["training"]["total_parameters"] / 5

    # Only static episodes, minus the held-out one, were used.
    infos = read_episode_infos(dataset)
    static = sorted(e.episode_index for e in infos if e.condition == "static")
    assert meta["training"]["train_episodes"] == static[:-1]
    assert meta["training"]["heldout_episodes"] == static[-1:]
    assert set(meta["training"]["episodes_seen"]) <= set(static[:-1])
    # one record of the run's outcome, inside the checkpoint; the run folder keeps the resume fingerprint
    assert sorted(p.name for p in run.glob("*.json")) == ["run_config.json"]


def test_heldout_evaluation_against_holding_still(trained, dataset):
    """Static held-out episode, dynamic (perturbed) anchors."""
    from eventvla.policy.evaluate import MM_STEPS, evaluate_policy

    meta = json.loads((trained["final"] / "eventvla.json").read_text())
    report = evaluate_policy(trained["run"], dataset, anchor_stride=2, batch_size=8)
    assert report["static_source"] == "heldout" and report["static"]["episodes"] == 1
    assert report["static"]["anchors"] == 2 and report["dynamic_perturbed"]["anchors"] == 4
    assert report["static"]["policy_mse"] > 0 and report["static"]["hold_mse"] > 0
    # errors in mm and gripper agreement; the hold is the command being executed, one step behind
    # the demonstration's first action (the teleoperator moves at most about 8 mm per step)
    block = report["static"]
    assert 0 <= block["hold_mm_step0"] < 10 and block["policy_mm"] > 0 and block["hold_mm"] > block["hold_mm_step0"]
    assert 0 <= block["policy_gripper_agreement"] <= 1 and 0 <= block["hold_gripper_agreement"] <= 1
    steps = sorted(int(k.removeprefix("policy_mm_step")) for k in block if k.startswith("policy_mm_step"))
    assert steps == [k for k in MM_STEPS if k < meta["chunk_size"]] and steps
    assert block["ratio_to_hold_xyz"] == block["policy_mse_xyz"] / block["hold_mse_xyz"]


@pytest.mark.slow  # a second interpreter importing lerobot (20 s); in-process reloads run in the fast suite
def test_the_finetuned_policy_reloads_in_a_fresh_offline_process(trained, dataset, tmp_path):
    """The adapter reloads in a fresh, offline process and predicts the same chunk for the same noise."""
    run = trained["run"]
    policy = load_policy(run, expect_variant="tiny", device="cpu")
    ds = _frames(dataset)
    expected = policy.predict_chunk(policy.make_batch(ds), policy.flow_noise([11, 12])).actions
    torch.save(expected, tmp_path / "expected.pt")
    code = (f"import sys, torch; sys.path.insert(0, r'{HERE}'); from test_train import _frames;"
            "from eventvla.policy.adapter import load_policy;"
            f"p = load_policy(r'{run}', device='cpu'); fr = _frames(r'{dataset}');"
            "a = p.predict_chunk(p.make_batch(fr), p.flow_noise([11, 12])).actions;"
            f"print('MAXDIFF', float((a - torch.load(r'{tmp_path / 'expected.pt'}')).abs().max()))")
    env = {"HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "OMP_NUM_THREADS": "2", "PATH": "/usr/bin:/bin"}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=180)
    line = [ln for ln in res.stdout.splitlines() if ln.startswith("MAXDIFF")]
    assert line, res.stderr[-3000:]
    assert float(line[0].split()[1]) == 0.0
    # loading a policy prints nothing that is not about the run (PEFT's version notice, loss_type note)
    assert "FutureWarning" not in res.stderr and "loss_type" not in res.stderr, res.stderr[-2000:]


def test_the_finetuned_policy_reloads_in_process_and_predicts_a_chunk(trained, dataset):
    policy = load_policy(trained["run"], expect_variant="tiny", device="cpu")
    out = policy.predict_chunk(policy.make_batch(_frames(dataset)), policy.flow_noise([11, 12]))
    assert out.actions.shape == (2, policy.chunk_size, policy.action_dim) and torch.isfinite(out.actions).all()
    assert policy.metadata["kind"] == "lora" and policy.peft_model is None  # merged into plain weights


def _frames(root):
    from eventvla.policy.data import open_dataset

    ds = open_dataset(root, [0], chunk_size=50, with_chunks=False)
    return [ds[0], ds[10]]


def test_lora_without_a_base_is_refused(dataset, tmp_path):
    from eventvla.policy.train import TrainError

    with pytest.raises(TrainError, match="init_from"):
        train(load_config("finetune", TrainConfig, [*FAST, f"dataset_dir={dataset}", "init_from=",
                                                    f"output_dir={tmp_path / 'x'}"]))


def test_finetune_from_another_variant_fails_clearly(trained, dataset, tmp_path):
    from eventvla.policy.train import TrainError

    base = trained["base"]
    with pytest.raises(TrainError, match="variant is 'tiny', expected 'pi05'"):
        train(load_config("finetune", TrainConfig, [*FAST, f"dataset_dir={dataset}", f"init_from={base}",
                                                    "policy=pi05", "policy.device=cpu", f"output_dir={tmp_path / 'f'}"]))


def test_finetune_with_another_architecture_than_the_base_fails_clearly(trained, dataset, tmp_path):
    from eventvla.policy.adapter import read_metadata, resolve_checkpoint
    from eventvla.policy.train import TrainError

    base = trained["base"]
    size = read_metadata(resolve_checkpoint(base))["policy_config"]["image_size"]
    with pytest.raises(TrainError, match=f"trained with policy.image_size={size}, the config says policy.image_size=84"):
        train(load_config("finetune", TrainConfig, [*FAST, f"dataset_dir={dataset}", f"init_from={base}",
                                                    "policy.image_size=84", f"output_dir={tmp_path / 'f'}"]))
    assert not (tmp_path / "f").exists() or not any((tmp_path / "f").iterdir())  # nothing blocks the corrected rerun


def test_finetune_from_a_lerobot_checkpoint_through_pretrained_dir(trained, dataset, tmp_path):
    """The real pi05's path (README: a local lerobot checkpoint, ``init_from=`` empty), on the tiny sizes: a
    lerobot-format model.safetensors is loaded as the base, LoRA trains on it, and the output rebuilds it."""
    from safetensors.torch import save_file

    from eventvla.policy.adapter import load_policy

    base = load_policy(trained["base"], device="cpu").policy
    stock = tmp_path / "stock"
    stock.mkdir()
    save_file({k: v.contiguous() for k, v in base.state_dict().items()}, str(stock / "model.safetensors"))
    out = train(load_config("finetune", TrainConfig, [
        *FAST, f"dataset_dir={dataset}", "init_from=", f"policy.pretrained_dir={stock}", "steps=2",
        "checkpoint_every=2", "lora.r=4", "lora.alpha=8", f"output_dir={tmp_path / 'ft'}"]))
    tuned = dict(load_policy(out, device="cpu").policy.named_parameters())
    frozen = [n for n in tuned if "vision_tower" in n and n.endswith("weight")]
    assert frozen  # outside the LoRA targets: the pretrained weights, not a fresh initialisation
    for name in frozen[:3]:
        assert torch.equal(tuned[name], base.state_dict()[name]), name


def test_pi05_variant_builds_on_meta_with_lora():
    from policy_helpers import FEATURES

    from eventvla.policy.adapter import build_policy
    from eventvla.policy.variants import PolicyConfig

    handle = build_policy(PolicyConfig(variant="pi05", image_size=224, dtype="bfloat16"), FEATURES, device="meta")
    total = handle.num_parameters()
    trainable = handle.attach_lora(r=16, alpha=32)
    print(f"pi05 parameters {total:,}; LoRA r=16 trainable {trainable:,}")
    assert 3.5e9 < total < 4.5e9
    assert 1e6 < trainable < 0.02 * total
    assert handle.feature_shape == (2, 256, 2048)


def test_finetune_with_dataset_normalization_replaces_the_base_stats(dataset, tmp_path):
    base = tmp_path / "base"
    train(load_config("train_base", TrainConfig, [*FAST, f"dataset_dir={dataset}", f"output_dir={base}",
                                                  "steps=1", "checkpoint_every=1", "episodes=all"]))
    run = tmp_path / "ft"
    final = train(load_config("finetune", TrainConfig, [*FAST, f"dataset_dir={dataset}", f"init_from={base}",
                                                        f"output_dir={run}", "steps=1", "checkpoint_every=1",
                                                        "normalization=dataset"]))
    assert json.loads((final / "eventvla.json").read_text())["normalization"] == "dataset"
    # static episodes only vs the base's all episodes: other quantiles
    assert (final / "stats.json").read_text() != (base / "final" / "stats.json").read_text()


def test_episodes_by_task_and_balance_tasks_choose_what_one_epoch_reads(dataset, tmp_path):
    import dataclasses
    import shutil

    from eventvla.episodes import write_episode_infos

    # a copy of the dataset whose sidecar names two tasks: a = episodes 0 1 2 4, b = 3 5 (3 static, 5 dynamic)
    root = Path(shutil.copytree(dataset, tmp_path / "two_tasks"))
    infos = [dataclasses.replace(e, task="b" if e.episode_index in (3, 5) else "a") for e in read_episode_infos(root)]
    write_episode_infos(root, infos)
    frames = {e.episode_index: e.num_frames for e in infos}
    final = train(load_config("train_base", TrainConfig, [*FAST, f"dataset_dir={root}", f"output_dir={tmp_path / 'r'}",
                                                          "steps=1", "checkpoint_every=1", "episodes=all",
                                                          "episodes_by_task={b: static}", "balance_tasks=true"]))
    training = json.loads((final / "eventvla.json").read_text())["training"]
    assert training["train_episodes"] == [0, 1, 2, 3, 4]  # b's dynamic episode 5 left out
    task_a, task_b = sum(frames[e] for e in (0, 1, 2, 4)), frames[3]
    assert training["frames"] == task_a + task_b
    assert training["frames_per_epoch"] == 2 * task_a  # b's frames repeated up to a's count


def test_balanced_by_task_repeats_the_smaller_tasks_frames(dataset):
    from eventvla.policy.data import balanced_by_task, open_dataset
    from eventvla.policy.memory import arrow_table, column_array

    items = open_dataset(dataset, [0, 1, 2, 3], chunk_size=50)
    n = {e.episode_index: e.num_frames for e in read_episode_infos(dataset)}
    balanced = balanced_by_task(items, {0: "a", 1: "a", 2: "a", 3: "b"})
    a, b = n[0] + n[1] + n[2], n[3]
    episode = column_array(arrow_table(items.hf_dataset), "episode_index")[balanced.indices]
    assert (episode == 3).sum() == a and (episode != 3).sum() == a  # task b's one episode, repeated up to a
    assert sorted(set(balanced.indices)) == list(range(a + b))  # nothing dropped
    assert int(balanced[len(balanced) - 1]["episode_index"]) == 3  # the items are the dataset's own


def test_random_shift_moves_content_and_is_training_only():
    from eventvla.policy.augment import AugmentSettings, ImageAugment, random_shift

    img = torch.zeros(6, 3, 16, 16)
    img[:, :, 8, 8] = 1.0
    out = random_shift(img, 3, torch.Generator().manual_seed(0))
    assert out.shape == img.shape
    where = [tuple(torch.nonzero(o[0] == 1.0)[0].tolist()) for o in out]
    assert all(abs(y - 8) <= 3 and abs(x - 8) <= 3 for y, x in where) and len(set(where)) > 1
    flat = torch.full((2, 3, 8, 8), 0.25)
    assert torch.equal(random_shift(flat, 2, torch.Generator()), flat)  # replicate padding: no black borders
    off = ImageAugment(AugmentSettings(shift_px=0))
    batch = {"cam": img, "task": ["x"] * 6}
    assert off(batch, ("cam",)) is batch  # off: the batch passes untouched
    with pytest.raises(ValueError, match="shift_px"):
        ImageAugment(AugmentSettings(shift_px=-1))


def test_resume_refuses_a_tampered_training_state_without_running_it(dataset, tmp_path):
    import os
    import pickle

    from eventvla.policy.train import TrainError

    run = tmp_path / "base"
    args = [*FAST, f"dataset_dir={dataset}", f"output_dir={run}", "steps=4", "checkpoint_every=2"]
    train(load_config("train_base", TrainConfig, [*args, "max_steps_per_run=2"]))
    ckpt = run / "checkpoints" / "step_00000002"
    assert sorted(p.name for p in ckpt.iterdir()) == ["trainable.safetensors", "training_state.json",
                                                      "training_state.safetensors"]  # no pickle anywhere
    marker = tmp_path / "code_ran"

    class Payload:
        def __reduce__(self):
            return os.system, (f"touch {marker}",)

    (ckpt / "training_state.safetensors").write_bytes(pickle.dumps({"optimizer": Payload()}))
    with pytest.raises(TrainError, match="training_state.safetensors.*not an eventvla training state|"
                                         "not an eventvla training state"):
        train(load_config("train_base", TrainConfig, args))
    assert not marker.exists()


def test_resume_refuses_a_run_of_another_config_naming_the_key(dataset, tmp_path):
    from eventvla.policy.train import TrainError

    run = tmp_path / "base"
    args = [*FAST, f"dataset_dir={dataset}", f"output_dir={run}", "steps=4", "checkpoint_every=2"]
    train(load_config("train_base", TrainConfig, [*args, "max_steps_per_run=2"]))
    with pytest.raises(TrainError, match=r"another config .*optim.lr|another config .*optim"):
        train(load_config("train_base", TrainConfig, [*args, "optim.lr=0.5"]))


def test_gradient_checkpointing_trains_the_same_steps(dataset, tmp_path):
    # Recomputing activations in the backward pass changes memory, not the maths: the same losses.
    losses = {}
    for on in ("false", "true"):
        run = tmp_path / f"gc_{on}"
        train(load_config("train_base", TrainConfig, [*FAST, f"dataset_dir={dataset}", f"output_dir={run}",
                                                      "steps=3", "checkpoint_every=3", f"gradient_checkpointing={on}"]))
        losses[on] = [m["loss"] for m in _metrics(run)]
    assert len(losses["true"]) == 3
    assert losses["true"] == pytest.approx(losses["false"], rel=1e-4)


def test_pi05_shallow_keeps_every_stock_width_and_only_drops_layers():
    from policy_helpers import FEATURES

    from eventvla.policy.adapter import build_policy
    from eventvla.policy.variants import PolicyConfig, get_variant

    stock, shallow = get_variant("pi05"), get_variant("pi05_shallow")
    for part in ("vlm", "expert", "vision"):
        a, b = getattr(stock, part).__dict__, getattr(shallow, part).__dict__
        changed = {k for k in a if a[k] != b[k]}
        assert changed == ({"num_hidden_layers"} if part == "vision" else {"depth"})
    assert shallow.vocab_size == stock.vocab_size
    full = build_policy(PolicyConfig(variant="pi05", image_size=224), FEATURES, device="meta")
    small = build_policy(PolicyConfig(variant="pi05_shallow", image_size=224), FEATURES, device="meta")
    full_shapes = {tuple(p.shape) for p in full.policy.parameters()}
    assert {tuple(p.shape) for p in small.policy.parameters()} <= full_shapes  # no new tensor shape
    assert small.feature_shape == full.feature_shape == (2, 256, 2048)
    assert small.num_parameters() < 0.45 * full.num_parameters()  # 1.6 B: the embedding and lm_head stay


def test_rehearsal_mixes_seeded_base_frames_into_every_batch(dataset, tmp_path):
    from eventvla.policy.data import Rehearsal, open_dataset, select_episodes

    source = open_dataset(dataset, select_episodes(dataset, "dynamic"), 50)
    rehearsal = Rehearsal(source, count=2, seed=3)
    own = torch.utils.data.default_collate([source[0], source[1]])
    mixed, again, later = rehearsal.mix(own, 7), rehearsal.mix(own, 7), rehearsal.mix(own, 8)
    assert len(mixed["task"]) == 4 and mixed["action"].shape[0] == 4
    torch.testing.assert_close(mixed["action"][:2], own["action"])  # the batch's own frames first
    assert torch.equal(mixed["index"], again["index"])  # the step seeds the draw: a resume draws the same
    assert not torch.equal(mixed["index"][2:], later["index"][2:])
    dynamic = {e.episode_index for e in read_episode_infos(dataset) if e.condition == "dynamic"}
    assert set(mixed["episode_index"][2:].tolist()) <= dynamic

    base = tmp_path / "base"
    train(load_config("train_base", TrainConfig, [*FAST, f"dataset_dir={dataset}", f"output_dir={base}",
                                                  "steps=1", "checkpoint_every=1", "episodes=all"]))
    final = train(load_config("finetune", TrainConfig, [
        *FAST, f"dataset_dir={dataset}", f"init_from={base}", f"output_dir={tmp_path / 'ft'}", "steps=1",
        "checkpoint_every=1", f"rehearsal.dataset_dir={dataset}", "rehearsal.episodes=dynamic", "rehearsal.share=0.5"]))
    record = json.loads((final / "eventvla.json").read_text())["training"]["rehearsal"]
    assert record["frames_per_batch"] == 2 and record["frames"] == len(source)
    with pytest.raises(TrainError, match=r"rehearsal.share=1.5"):
        train(load_config("finetune", TrainConfig, [*FAST, f"dataset_dir={dataset}", f"init_from={base}",
                                                    f"output_dir={tmp_path / 'bad'}", f"rehearsal.dataset_dir={dataset}",
                                                    "rehearsal.share=1.5"]))


def test_a_finished_run_is_done_for_its_config_refused_for_another_and_redone_with_overwrite(dataset, tmp_path):
    from typer.testing import CliRunner

    from eventvla.cli import app

    run = tmp_path / "base"
    args = [*FAST, f"dataset_dir={dataset}", f"output_dir={run}", "steps=1", "checkpoint_every=1", "episodes=all"]
    final = train(load_config("train_base", TrainConfig, args))
    weights = final / "model.safetensors"
    stamp = weights.stat().st_mtime_ns
    assert train(load_config("train_base", TrainConfig, args)) == final  # the same config: done
    assert weights.stat().st_mtime_ns == stamp  # nothing rewritten
    result = CliRunner().invoke(app, ["train-base", *args, "optim.lr=0.5"])
    assert result.exit_code == 2 and "overwrite=true" in result.output and "optim" in result.output
    assert weights.stat().st_mtime_ns == stamp
    again = train(load_config("train_base", TrainConfig, [*args, "optim.lr=0.5", "overwrite=true"]))
    assert again == final and weights.stat().st_mtime_ns != stamp
    assert json.loads((run / "run_config.json").read_text())["optim"]["lr"] == 0.5
    stamp = weights.stat().st_mtime_ns
    assert train(load_config("train_base", TrainConfig, [*args, "optim.lr=0.5"])) == final  # done, without overwrite
    assert weights.stat().st_mtime_ns == stamp
    printed = CliRunner().invoke(app, ["train-base", "--print-config"])
    assert "overwrite: false" in printed.output


@pytest.mark.slow
def test_sigkilled_train_base_resumes_to_the_uninterrupted_weights(dataset, tmp_path, sigkill_cli):
    """A real kill: train-base in a subprocess is SIGKILLed after its first checkpoint, then rerun; the
    result equals an uninterrupted run's weights (RNG, data order and optimizer state are restored)."""
    from safetensors.torch import load_file

    args = [*FAST, f"dataset_dir={dataset}", "steps=6", "checkpoint_every=2", "episodes=all", "seed=3"]
    reference = train(load_config("train_base", TrainConfig, [*args, f"output_dir={tmp_path / 'ref'}"]))
    run = tmp_path / "killed"
    sigkill_cli(["train-base", *args, f"output_dir={run}"], ready=lambda: (run / "checkpoints" / "last.json").exists())
    assert not (run / "_SUCCESS").exists()
    killed_at = json.loads((run / "checkpoints" / "last.json").read_text())["step"]
    assert 0 < killed_at < 6
    final = train(load_config("train_base", TrainConfig, [*args, f"output_dir={run}"]))
    assert json.loads((final / "eventvla.json").read_text())["training"]["resumed_from_step"] == killed_at
    assert [m["step"] for m in _metrics(run)] == list(range(1, 7))  # one curve, no step twice
    ours, theirs = load_file(str(final / "model.safetensors")), load_file(str(reference / "model.safetensors"))
    assert ours.keys() == theirs.keys()
    for name, tensor in theirs.items():
        torch.testing.assert_close(ours[name], tensor, atol=1e-6, rtol=0, msg=name)
