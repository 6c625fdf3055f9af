"""`mafnet eval` end to end on a KITTI 2015 fixture: the JSON holds exactly what disparity_metrics computes."""
import json

import cv2
import numpy as np
import pytest

from mafnet_ros.baselines import SGBMBaseline
from mafnet_ros.checkpoint import load_checkpoint, save_checkpoint
from mafnet_ros.data.synthetic import DATA_VERSION
from mafnet_ros.evaluate import evaluate, format_table, main, training_overlap
from mafnet_ros.inference import StereoEstimator
from mafnet_ros.metrics import aggregate, disparity_metrics

H, W, D = 64, 256, 8.0


def kitti_sample(seed: int) -> dict:
    """A textured pair with constant disparity D; some GT missing, an occluded band, a foreground box."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur((rng.random((H, W + int(D), 3)) * 255).astype(np.uint8), (3, 3), 0)
    left, right = np.ascontiguousarray(tex[:, :W]), np.ascontiguousarray(tex[:, int(D):int(D) + W])
    valid = rng.random((H, W)) > 0.3  # KITTI GT is sparse
    noc = valid.copy()
    noc[:, 200:210] = False
    obj = np.zeros((H, W), np.uint8)
    obj[20:40, 100:160] = 1
    return {"left": left, "right": right, "disparity": np.where(valid, D, 0).astype(np.float32), "valid": valid,
            "noc": noc, "obj_map": obj, "name": f"{seed:06d}_10"}


def write_kitti2015(root, samples):
    """KITTI 2015 layout: training/image_2|image_3 RGB PNG, disp_occ_0|disp_noc_0 uint16 PNG (d*256, 0 = none), obj_map."""
    t = root / "training"
    for sub in ("image_2", "image_3", "disp_occ_0", "disp_noc_0", "obj_map"):
        (t / sub).mkdir(parents=True)
    for s in samples:
        f = s["name"] + ".png"
        cv2.imwrite(str(t / "image_2" / f), cv2.cvtColor(s["left"], cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(t / "image_3" / f), cv2.cvtColor(s["right"], cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(t / "disp_occ_0" / f), np.where(s["valid"], s["disparity"] * 256, 0).astype(np.uint16))
        cv2.imwrite(str(t / "disp_noc_0" / f), np.where(s["noc"], s["disparity"] * 256, 0).astype(np.uint16))
        cv2.imwrite(str(t / "obj_map" / f), s["obj_map"])


@pytest.fixture(scope="module")
def samples():
    return [kitti_sample(0), kitti_sample(1)]


def test_evaluate_scores_every_method_with_disparity_metrics(samples, random_checkpoint):
    est = StereoEstimator.load(random_checkpoint, device="cpu")
    sgbm = SGBMBaseline()
    result = evaluate(samples, [("MAFNet", est), ("OpenCV SGBM", sgbm)], "kitti2015", progress=False)
    assert result["aggregation"] == "pooled" and result["images"] == 2 and result["image_size"] == [H, W]
    for name, model in (("MAFNet", est), ("OpenCV SGBM", sgbm)):
        rows = result["methods"][name]["per_image"]
        direct = [disparity_metrics(model.predict(s["left"], s["right"]), s["disparity"], s["valid"],
                                    noc=s["noc"], obj_map=s["obj_map"]) for s in samples]
        for row, ref in zip(rows, direct):
            assert {k: row[k] for k in ref} == pytest.approx(ref, nan_ok=True)
        summary = result["methods"][name]["summary"]
        assert {k: summary[k] for k in ("d1", "d1_bg", "d1_fg_noc", "epe")} == pytest.approx(
            {k: aggregate(direct)[k] for k in ("d1", "d1_bg", "d1_fg_noc", "epe")})
        # KITTI 2015 pools pixels: D1-all = all outliers / all GT pixels of both images
        outliers = sum(r["d1"] * r["count"] / 100 for r in direct)
        assert summary["d1"] == pytest.approx(100 * outliers / sum(r["count"] for r in direct))
    # SGBM sees the constant disparity wherever it is valid
    assert result["methods"]["OpenCV SGBM"]["summary"]["bad1_noc"] < 50
    table = format_table(result)
    assert "D1-bg" in table and "D1-all noc" in table and "OpenCV SGBM" in table


def test_cli_on_kitti2015_fixture(tmp_path, samples, random_checkpoint):
    root = tmp_path / "kitti2015"
    write_kitti2015(root, samples)
    out = tmp_path / "eval"
    rc = main(["--dataset", "kitti2015", "--root", str(root), "--split", "all", "--checkpoint",
               str(random_checkpoint), "--baselines", "sgbm,bm", "--out", str(out), "--device", "cpu"])
    assert rc == 0
    result = json.loads((out / "results.json").read_text())
    assert set(result["methods"]) == {"MAFNet (random.pt)", "OpenCV SGBM", "OpenCV BM"}
    assert result["images"] == 2
    est = StereoEstimator.load(random_checkpoint, device="cpu")
    direct = [disparity_metrics(est.predict(s["left"], s["right"]), s["disparity"], s["valid"], noc=s["noc"],
                                obj_map=s["obj_map"]) for s in samples]
    summary = result["methods"]["MAFNet (random.pt)"]["summary"]
    ref = aggregate(direct)
    for key in ("d1", "d1_bg", "d1_fg", "d1_noc", "epe", "density"):
        assert summary[key] == pytest.approx(ref[key])
    md = (out / "results.md").read_text()
    assert "| Method | D1-bg | D1-fg | D1-all | D1-bg noc | D1-fg noc | D1-all noc | Density (%) | Time (ms) |" in md
    assert "pooled over all pixels" in md and "WARNING" not in md and "warning" not in result
    assert (out / "preview.png").is_file()

    # a checkpoint fine-tuned on every KITTI 2015 pair: scoring its pairs says so, in the files too
    model, meta = load_checkpoint(random_checkpoint)
    tuned = tmp_path / "tuned.pt"
    save_checkpoint(model, tuned, metadata={**meta, "training_data": ["kitti2012", "kitti2015"], "train_split": "all"})
    rc = main(["--dataset", "kitti2015", "--root", str(root), "--checkpoint", str(tuned), "--baselines", "bm",
               "--out", str(out), "--device", "cpu"])
    assert rc == 0
    result = json.loads((out / "results.json").read_text())
    assert result["split"] == "val" and "training pairs" in result["warning"]
    assert "WARNING: the checkpoint was trained on kitti2015 split 'all'" in (out / "results.md").read_text()


def test_training_overlap():
    """Which (trained split, scored split) pairs share images (readers' splits: all = train + val)."""
    def meta(split, data=("kitti2015",)):
        return {"training_data": list(data), "train_split": split}

    assert training_overlap(meta("train"), "kitti2015", "val") is None  # the kitti-finetune preset
    assert training_overlap(meta("all"), "kitti2015", "val")
    assert training_overlap(meta("train"), "kitti2015", "all")
    assert training_overlap(meta("train"), "kitti2015", "train")
    assert training_overlap(meta("all"), "kitti2012", "val") is None  # another dataset
    assert training_overlap(meta("all"), "kitti2015", "test") is None
    assert training_overlap(meta("train", ["middlebury"]), "middlebury", "all")
    assert training_overlap(meta("train", ["sceneflow"]), "sceneflow", "test") is None
    assert training_overlap({"training_data": "synthetic-mixed"}, "synthetic-photo", "val") is None  # the shipped weights
    assert training_overlap({}, "kitti2015", "val") is None
    # older checkpoints: the split from their train_config, else a "may"
    assert training_overlap({"train_config": {"datasets": ["kitti2015"], "train_split": "all"}}, "kitti2015", "val")
    assert training_overlap({"train_config": {"datasets": ["kitti2015"], "train_split": "train"}}, "kitti2015", "val") is None
    assert "may have seen" in training_overlap({"training_data": ["kitti2015"]}, "kitti2015", "val")


def test_middlebury_is_a_weighted_per_image_mean(samples):
    a, b = dict(samples[0], name="Motorcycle"), dict(samples[1], name="MotorcycleE")
    b["right"] = np.roll(b["right"], 3, axis=1)  # make the two images score differently
    sgbm = SGBMBaseline()
    result = evaluate([a, b], [("OpenCV SGBM", sgbm)], "middlebury", progress=False)
    rows = [disparity_metrics(sgbm.predict(s["left"], s["right"]), s["disparity"], s["valid"], noc=s["noc"])
            for s in (a, b)]
    assert rows[0]["bad2_noc"] != pytest.approx(rows[1]["bad2_noc"])
    summary = result["methods"]["OpenCV SGBM"]["summary"]
    assert result["aggregation"] == "mean"
    assert summary["bad2_noc"] == pytest.approx((rows[0]["bad2_noc"] + 0.5 * rows[1]["bad2_noc"]) / 1.5)
    assert summary["epe"] == pytest.approx((rows[0]["epe"] + 0.5 * rows[1]["epe"]) / 1.5)


def test_middlebury_clips_estimates_to_ndisp_as_its_sdk_does(samples):
    """MiddEval3's evaldisp clips every estimate (not the holes) to [0, ndisp] before scoring."""
    class Constant:
        def __init__(self, value):
            self.value = value

        def predict(self, left, right):
            d = np.full(left.shape[:2], self.value, np.float32)
            d[:, :5] = np.nan  # holes stay holes (filled from their neighbours, as elsewhere)
            return d

    s = dict(samples[0], name="Motorcycle", calib={"ndisp": 6})  # GT: D = 8 px
    above = evaluate([s], [("above", Constant(20.0))], "middlebury", progress=False)
    assert above["methods"]["above"]["summary"]["epe"] == pytest.approx(D - 6)
    below = evaluate([s], [("below", Constant(-3.0))], "middlebury", progress=False)
    assert below["methods"]["below"]["summary"]["epe"] == pytest.approx(D)
    kitti = evaluate([s], [("above", Constant(20.0))], "kitti2015", progress=False)  # KITTI: no such rule
    assert kitti["methods"]["above"]["summary"]["epe"] == pytest.approx(20 - D)


def test_cli_on_generated_synthetic_validation_set(tmp_path, random_checkpoint):
    from mafnet_ros.data import build_dataset

    out = tmp_path / "eval"
    rc = main(["--dataset", "synthetic-layered", "--size", "64", "256", "--length", "2", "--seed", "5",
               "--checkpoint", str(random_checkpoint), "--baselines", "none", "--out", str(out), "--device", "cpu"])
    assert rc == 0
    result = json.loads((out / "results.json").read_text())
    assert result["max_disparity"] == 192 and list(result["methods"]) == ["MAFNet (random.pt)"]
    assert result["synthetic_data_version"] == DATA_VERSION  # the sets change with the generator
    ds = build_dataset("synthetic-layered", split="val", size=(64, 256), length=2, seed=5)
    est = StereoEstimator.load(random_checkpoint, device="cpu")
    direct = [disparity_metrics(est.predict(s["left"], s["right"]), s["disparity"], s["valid"], max_disparity=192)
              for s in (ds[0], ds[1])]
    summary = result["methods"]["MAFNet (random.pt)"]["summary"]
    for key in ("epe", "bad1", "bad2", "bad3", "d1", "density", "count"):
        assert summary[key] == pytest.approx(aggregate(direct)[key])


def test_cli_on_middlebury_fixture_scores_in_full_resolution_pixels(tmp_path, random_checkpoint, capsys):
    """MiddEval3 trainingH and trainingF hold the same scene at two sizes: H's errors count twice."""
    from test_data_readers import _two_view_scene

    from mafnet_ros.data import build_dataset

    for res in ("H", "F"):
        d = tmp_path / "MiddEval3" / f"training{res}" / "Adirondack"
        _two_view_scene(d, d, 3)
    results = {}
    for res in ("H", "F"):
        out = tmp_path / f"eval{res}"
        assert main(["--dataset", "middlebury", "--root", str(tmp_path), "--resolution", res, "--baselines", "sgbm",
                     "--checkpoint", str(random_checkpoint), "--out", str(out), "--device", "cpu"]) == 0
        results[res] = json.loads((out / "results.json").read_text())
    assert (results["H"]["error_scale"], results["F"]["error_scale"]) == (2.0, 1.0)
    assert "full-resolution px" in (tmp_path / "evalH" / "results.md").read_text()
    s = build_dataset("middlebury", tmp_path, split="all", resolution="F")[0]
    direct = disparity_metrics(SGBMBaseline().predict(s["left"], s["right"]), s["disparity"], s["valid"], noc=s["noc"])
    h, f = (results[r]["methods"]["OpenCV SGBM"]["summary"] for r in ("H", "F"))
    assert f["epe_noc"] == pytest.approx(direct["epe_noc"]) and h["epe_noc"] == pytest.approx(2 * direct["epe_noc"])
    assert main(["--dataset", "kitti2015", "--root", str(tmp_path), "--resolution", "H"]) == 2
    assert "--resolution is for middlebury" in capsys.readouterr().err


def test_dense_scores_the_networks_d1(tmp_path, random_checkpoint):
    """--dense: D1 everywhere (density 100 %), as the paper's tables score; default: the estimator's
    output with its invalid pixels (no right-image counterpart, saturated) filled like holes."""
    from mafnet_ros.data import build_dataset

    common = ["--dataset", "synthetic-layered", "--size", "64", "256", "--length", "2", "--seed", "5",
              "--checkpoint", str(random_checkpoint), "--baselines", "none", "--device", "cpu"]
    assert main([*common, "--dense", "--out", str(tmp_path / "dense")]) == 0
    assert main([*common, "--out", str(tmp_path / "masked")]) == 0
    dense, masked = (json.loads((tmp_path / d / "results.json").read_text())["methods"] for d in ("dense", "masked"))
    assert list(dense) == ["MAFNet (random.pt, dense D1)"]
    summary = dense["MAFNet (random.pt, dense D1)"]["summary"]
    est = StereoEstimator.load(random_checkpoint, device="cpu")
    ds = build_dataset("synthetic-layered", split="val", size=(64, 256), length=2, seed=5)
    rows = [disparity_metrics(est.predict_dense(s["left"], s["right"]), s["disparity"], s["valid"], max_disparity=192)
            for s in (ds[0], ds[1])]
    assert summary["epe"] == pytest.approx(aggregate(rows)["epe"]) and summary["density"] == 100.0
    assert masked["MAFNet (random.pt)"]["summary"]["density"] < 100.0  # a random network leaves invalid pixels
    d = est.predict_dense(ds[0]["left"], ds[0]["right"])
    p = est.predict(ds[0]["left"], ds[0]["right"])
    assert np.isfinite(d).all() and np.array_equal(d[np.isfinite(p)], p[np.isfinite(p)])


def test_missing_root_is_a_clear_error(tmp_path, capsys):
    assert main(["--dataset", "kitti2012"]) == 2
    assert "--root is required for kitti2012" in capsys.readouterr().err
    assert main(["--dataset", "middlebury", "--root", str(tmp_path / "nowhere")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["--dataset", "kitti2015", "--root", str(tmp_path), "--split", "test"]) == 2
    assert "no public ground truth" in capsys.readouterr().err
    assert main(["--dataset", "real-motorcycle", "--checkpoint", str(tmp_path / "missing.pt")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["--dataset", "kitti2015", "--root", str(tmp_path)]) == 2  # an empty folder: the reader says what is missing
    assert "000000_10.png" in capsys.readouterr().err
    for extra, reason in [(["--limit", "-1"], "--limit -1 must be >= 1"), (["--length", "-3"], "--length -3 must be >= 1")]:
        assert main(["--dataset", "synthetic-photo", *extra]) == 2
        assert reason in capsys.readouterr().err
    for argv, reason in [(["--dataset", "real-motorcycle", "--root", str(tmp_path)], "--root does not apply"),
                         (["--dataset", "kitti2015", "--root", str(tmp_path), "--seed", "3"], "--seed does not apply"),
                         (["--dataset", "synthetic-photo", "--root", str(tmp_path), "--size", "64", "128"],
                          "--size does not apply to synthetic-photo read from --root")]:
        assert main(argv) == 2, argv
        assert reason in capsys.readouterr().err
    (tmp_path / "afile").write_text("x")
    assert main(["--dataset", "synthetic-photo", "--length", "1", "--out", str(tmp_path / "afile")]) == 2
    assert "cannot create --out" in capsys.readouterr().err


def test_a_corrupt_file_mid_dataset_is_a_clear_error_and_leaves_no_preview(tmp_path, samples, random_checkpoint, capsys):
    """A truncated image in a download: one line naming the pair, exit 2; no preview of a run that
    did not finish beside earlier results."""
    root = tmp_path / "k15"
    write_kitti2015(root, [dict(samples[0], name="000000_10"), dict(samples[1], name="000001_10")])
    data = (root / "training" / "image_2" / "000001_10.png").read_bytes()
    (root / "training" / "image_2" / "000001_10.png").write_bytes(data[:100])
    out = tmp_path / "eval"
    assert main(["--dataset", "kitti2015", "--root", str(root), "--split", "all", "--baselines", "none",
                 "--checkpoint", str(random_checkpoint), "--device", "cpu", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "pair 1 cannot be read" in err and "download that file again" in err, err
    assert not (out / "preview.png").exists() and not (out / "results.json").exists()


def test_size_options_take_hxw_as_every_other_command_and_h_w(capsys):
    """eval --size, train --crop/--synthetic-size: HxW as bench, export, synth-bag and demo spell a size,
    and the older H W; anything else is a usage error that names the option."""
    from mafnet_ros.evaluate import build_parser as eval_parser
    from mafnet_ros.train import build_parser as train_parser

    assert eval_parser().parse_args(["--dataset", "synthetic-photo", "--size", "64x128"]).size == [64, 128]
    assert eval_parser().parse_args(["--dataset", "synthetic-photo", "--size", "64", "128"]).size == [64, 128]
    assert train_parser().parse_args(["--crop", "96x384", "--synthetic-size", "224", "384"]).crop == [96, 384]
    for bad, said in ((["64", "128", "3"], "is not HEIGHTxWIDTH"), (["64x"], "is not HEIGHTxWIDTH"),
                      (["0x5"], "each side must be in")):
        with pytest.raises(SystemExit) as exc:
            eval_parser().parse_args(["--dataset", "synthetic-photo", "--size", *bad])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert f"--size '{' '.join(bad)}'" in err and said in err, err
