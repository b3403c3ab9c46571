"""The TorchScript bundle: export from a tiny random-init policy (via the adapter) and a random-init
decoder, load checks, and scores that match the Python modules in a process importing only torch."""

import json
import subprocess
import sys
import textwrap

import pytest
import torch

from eventvla.events.decoder import load_decoder
from eventvla.export import ExportConfig, export_bundle
from eventvla.policy.adapter import load_policy
from eventvla.runtime.bundle import BUNDLE_JSON, FORMAT_VERSION, PARTS, BundleError, load_bundle
from eventvla.runtime.schedulers import SchedulerConfig


def test_bundle_layout_and_metadata(run_dir):
    bundle = load_bundle(run_dir / "bundle")
    meta = bundle.meta
    assert meta["format_version"] == FORMAT_VERSION and meta["estimator"]["image_shape"] == [3, 64, 64]
    assert bundle.cameras == ["observation.images.front", "observation.images.wrist"]
    assert bundle.threshold("pick_place") == pytest.approx(0.075)
    assert meta["scheduler"]["horizon"] == 50 and meta["scheduler"]["estimator_every"] == 2
    assert meta["scheduler"]["beta"] == 1.2 and meta["scheduler"]["delay_steps"] == 5
    assert len(meta["policy"]["checkpoint_sha256"]) == 64 and meta["policy"]["variant"] == "tiny"
    assert meta["provenance"]["versions"]["torch"] == torch.__version__.split("+")[0] or \
        meta["provenance"]["versions"]["torch"] == torch.__version__
    assert meta["verification"]["max_abs_diff"] <= 1e-5
    assert meta["estimator"]["images"].startswith("float32 (B, 2, 3, 64, 64) in [0, 1]: the one accepted input")
    # another scheduler than the recorded one gets its preset as recorded from conf/scheduler at export
    assert bundle.scheduler_config(name="fixed_gap") == SchedulerConfig(name="fixed_gap", gap_steps=25)
    rtc = bundle.scheduler_config(name="rtc")
    assert (rtc.delay_steps, rtc.gap_steps) == (8, 20) and meta["scheduler_presets"]["rtc"]["gap_steps"] == 20
    assert bundle.scheduler_config(name="rtc", delay_steps=6).delay_steps == 6  # overrides win
    for part in PARTS.values():  # the metadata travels inside every TorchScript file too
        extra = {BUNDLE_JSON: ""}
        torch.jit.load(str(run_dir / "bundle" / part), _extra_files=extra)
        assert json.loads(extra[BUNDLE_JSON])["thresholds"]["tasks"]["moving_target"] == 0.02
    with pytest.raises(BundleError, match="calibrated tasks"):
        bundle.threshold("stacking")


def test_featdist_round_trip_thresholds_cameras_and_scores(run_dir):
    from eventvla.events.featdist import FeatureDistance

    bundle = load_bundle(run_dir / "bundle")
    # per task: its own threshold, and its cameras as weights in the bundle's camera order
    assert bundle.threshold("pick_place", "featdist") == pytest.approx(0.3)
    assert bundle.featdist_task("pick_place")["weights"] == [1.0, 0.0]
    assert bundle.featdist_task("moving_target")["weights"] == [1.0, 1.0]
    with pytest.raises(BundleError, match="no featdist threshold for task 'stacking'"):
        bundle.threshold("stacking", "featdist")
    with pytest.raises(BundleError, match="trigger 'psychic'"):
        bundle.threshold("pick_place", "psychic")
    # the scripted method equals the Python module on the same features (the vision encoder is stored once)
    gen = torch.Generator().manual_seed(3)
    anchor, current = torch.rand(2, 2, 3, 64, 64, generator=gen), torch.rand(2, 2, 3, 64, 64, generator=gen)
    with torch.no_grad():
        za, zn = bundle.estimator.encode(anchor), bundle.estimator.encode(current)
        for weights, cams in (([1.0, 0.0], [0]), ([0.0, 1.0], [1]), ([1.0, 1.0], [0, 1])):
            got = bundle.estimator.feature_distance(za, current, torch.tensor(weights))
            assert torch.allclose(got, FeatureDistance(2, cams)(za, zn), atol=1e-6)
        assert (bundle.estimator.feature_distance(za, anchor, torch.ones(2)).abs() < 1e-6).all()
    assert sorted(PARTS.values()) == ["decoder.pt", "estimator.pt"]  # no second copy of the encoder
    # a bundle without the featdist section names what to do
    meta = {**bundle.meta, "featdist": None}
    bare = type(bundle)(path=bundle.path, meta=meta, estimator=bundle.estimator, thresholds=bundle.thresholds)
    with pytest.raises(BundleError, match="featdist.enabled=true"):
        bare.threshold("pick_place", "featdist")


def test_bundle_scores_match_python_modules_in_a_torch_only_process(run_dir, tmp_path):
    policy = load_policy(run_dir / "finetune" / "final", device="cpu")
    decoder, _, _ = load_decoder(run_dir / "decoder")
    vision = policy.vision_encoder().eval()
    gen = torch.Generator().manual_seed(7)
    anchor, current = torch.rand(2, 2, 3, 64, 64, generator=gen), torch.rand(2, 2, 3, 64, 64, generator=gen)
    with torch.no_grad():
        feats = vision(anchor)
        expected = decoder(feats, vision(current))
    torch.save({"anchor": anchor, "current": current, "feats": feats, "expected": expected},
               tmp_path / "io.pt")
    script = textwrap.dedent(f"""
        import importlib.abc, json, sys
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path, target=None):
                if name.split(".")[0] == "eventvla":
                    raise ImportError("eventvla must not be imported here")
        sys.meta_path.insert(0, Block())
        import torch
        io = torch.load({str(tmp_path / "io.pt")!r})
        extra = {{"bundle.json": ""}}
        est = torch.jit.load({str(run_dir / "bundle" / "estimator.pt")!r}, _extra_files=extra)
        meta = json.loads(extra["bundle.json"])
        with torch.no_grad():
            a = est(io["feats"], io["current"])
            b = est.score_images(io["anchor"], io["current"])
            f = est.encode(io["anchor"])
        print(json.dumps({{"fwd": (a - io["expected"]).abs().max().item(),
                          "img": (b - io["expected"]).abs().max().item(),
                          "feat": (f - io["feats"]).abs().max().item(),
                          "thr": meta["thresholds"]["tasks"]["pick_place"],
                          "eventvla": any(m.startswith("eventvla") for m in sys.modules)}}))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["fwd"] <= 1e-5 and res["img"] <= 1e-5 and res["feat"] <= 1e-5
    assert res["thr"] == pytest.approx(0.075) and not res["eventvla"]
    assert expected.abs().max() > 0  # a real score, not a constant zero


def test_wrong_image_shape_dtype_range_or_camera_count_fails_naming_value_and_expectation(run_dir):
    est = load_bundle(run_dir / "bundle").estimator
    with pytest.raises(Exception, match=r"got shape \[1, 2, 3, 32, 32\], expected \(B, 2, 3, 64, 64\)"):
        est.encode(torch.rand(1, 2, 3, 32, 32))
    with pytest.raises(Exception, match=r"got shape \[1, 1, 3, 64, 64\], expected \(B, 2, 3, 64, 64\)"):
        est.encode(torch.rand(1, 1, 3, 64, 64))  # one camera of two
    with pytest.raises(Exception, match="got dtype uint8, expected float in \\[0, 1\\]"):
        est.score_images(torch.zeros(1, 2, 3, 64, 64, dtype=torch.uint8), torch.zeros(1, 2, 3, 64, 64, dtype=torch.uint8))
    with pytest.raises(Exception, match=r"values in \[0\.?0?, 255\.?0?\], expected \[0, 1\]"):
        est.encode(torch.full((1, 2, 3, 64, 64), 255.0).index_fill_(4, torch.tensor([0]), 0.0))
    assert est.encode(torch.rand(1, 2, 3, 64, 64)).shape[:2] == (1, 2)  # right input still works


def test_load_refuses_other_version_missing_parts_and_modified_files(run_dir, tmp_path):
    import shutil

    broken = tmp_path / "b"
    shutil.copytree(run_dir / "bundle", broken)
    meta = json.loads((broken / BUNDLE_JSON).read_text())
    (broken / BUNDLE_JSON).write_text(json.dumps({**meta, "format_version": 99}))
    with pytest.raises(BundleError, match="format_version"):
        load_bundle(broken)
    (broken / BUNDLE_JSON).write_text(json.dumps(meta))
    (broken / "thresholds.json").write_text("{}")
    with pytest.raises(BundleError, match="sha256"):
        load_bundle(broken)
    (broken / PARTS["decoder"]).unlink()
    with pytest.raises(BundleError, match="decoder.pt"):
        load_bundle(broken)
    with pytest.raises(BundleError, match="no such bundle"):
        load_bundle(tmp_path / "nope")


def test_export_refuses_inconsistent_inputs(run_dir, tmp_path):
    base = dict(run_dir=str(run_dir), policy_dir=str(run_dir / "finetune/final"),
                decoder_dir=str(run_dir / "decoder"), thresholds=str(run_dir / "thresholds.json"))
    bundle = run_dir / "bundle"
    before = {p: p.stat().st_mtime_ns for p in bundle.rglob("*") if p.is_file()}
    assert export_bundle(ExportConfig(**base, output_dir=str(bundle))) == bundle  # the same config: done
    assert {p: p.stat().st_mtime_ns for p in bundle.rglob("*") if p.is_file()} == before
    with pytest.raises(BundleError, match="another config.*seed.*overwrite=true") as err:
        export_bundle(ExportConfig(**base, output_dir=str(bundle), seed=5))
    assert err.value.exit_code == 2
    with pytest.raises(BundleError, match="horizon"):
        export_bundle(ExportConfig(**base, output_dir=str(tmp_path / "x"),
                                   scheduler=SchedulerConfig(horizon=40)))
    with pytest.raises(BundleError, match="none.json"):
        export_bundle(ExportConfig(**{**base, "thresholds": str(tmp_path / "none.json")},
                                   output_dir=str(tmp_path / "y")))
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_export_refuses_a_scheduler_other_than_the_calibrated_one_naming_both_values():
    from eventvla.export import check_calibrated_with

    doc = {"chunk_size": 50, "delay_steps": 5, "estimator_every_steps": 2, "consecutive": 2}
    check_calibrated_with(SchedulerConfig(), doc, "thresholds.json")  # the defaults agree
    with pytest.raises(BundleError, match=r"scheduler.delay_steps: .*delay_steps = 7 .*thresholds.json was "
                                          r"calibrated with delay_steps = 5"):
        check_calibrated_with(SchedulerConfig(delay_steps=7), doc, "thresholds.json")
    with pytest.raises(BundleError, match=r"scheduler.estimator_hz: .*estimator_every_steps = 1 .*= 2"):
        check_calibrated_with(SchedulerConfig(estimator_hz=30.0), doc, "thresholds.json")
    check_calibrated_with(SchedulerConfig(delay_steps=7), {"consecutive": 2}, "old.json")  # unrecorded: unchecked
