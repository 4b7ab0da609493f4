"""dimde-bench and dimde-eval end to end on the tiny bundle, and the real-data readers on shared/data."""
from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from dimde_cli.bench import main as bench_main
from dimde_cli.eval import main as eval_main
from dimde_measure.bench import parse_sweep
from dimde_infer.engine import EngineConfig
from dimde_infer.errors import DimdeError, InputError
from dimde_measure.gt_formats import (decode_nyu, decode_sun, detect_formats, find_frames, load, read_pgm16_le,
                                    velodyne_depth)
from dimde_infer.writers import write_depth_png

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
HAS_ONNX = importlib.util.find_spec("onnx") is not None
HAS_TORCH = importlib.util.find_spec("torch") is not None


def _invoke(main, args: list[str]):
    res = CliRunner().invoke(main, args)
    return res


# ------------------------------------------------------------------------------------------ bench

def test_bench_json_has_every_field(tiny_bundle: Path, tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    args = ["--bundle", str(tiny_bundle), "--frames", "3", "--warmup", "1", "--iterations", "2",
            "--json", str(out), "--markdown", "--no-progress", "--threads", "1"]
    ckpt = tiny_bundle.parent / f"{tiny_bundle.name}.ckpt"
    if HAS_TORCH and ckpt.is_file():
        args += ["--checkpoint", str(ckpt)]
    res = _invoke(bench_main, args)
    assert res.exit_code == 0, res.output
    assert "| stage | p50 ms |" in res.output and "PROJECTIONS" in res.output
    r = json.loads(out.read_text())
    assert r["format"] == "dimde-bench/1"
    for key in ("cpu", "cores", "onnxruntime"):
        assert r["machine"][key]
    assert r["provider"] == "auto" and set(r["providers"]) == {"static_net", "dynamic_net", "iebins_step"}
    assert r["size"] == {"height": 64, "width": 192} and r["iterations"] == 2 and r["frames"] == 3
    for stage in ("decode", "flow", "mask", "static", "iebins_1", "iebins_2", "upsample", "write"):
        s = r["stages"][stage]
        assert 0 < s["p50_ms"] <= s["p90_ms"] <= s["p99_ms"], stage
        assert s["runs"] == 3
    assert "iebins_3" not in r["stages"]
    e = r["end_to_end"]
    assert 0 < e["p50_ms"] <= e["p99_ms"] and e["fps"] > 0
    # the stages are inside the end-to-end time
    assert sum(s["mean_ms"] * s["runs"] for s in r["stages"].values()) / 3 <= e["mean_ms"] * 1.001
    assert r["peak_rss_mb"] > 10
    pl = r["pipeline"]                          # the threaded dimde-infer pipeline on the same video
    assert pl["frames"] == 4 and pl["wall_s"] > 0
    # wall_s is rounded to 1 ms and fps comes from the unrounded wall time
    assert 4 / (pl["wall_s"] + 5e-4) * 0.999 <= pl["fps"] <= 4 / max(pl["wall_s"] - 5e-4, 1e-9) * 1.001
    assert "Threaded pipeline" in res.output
    if not HAS_ONNX:
        assert r["graphs"]["note"] == "FLOPs need `pip install onnx`"
        return
    g = r["graphs"]
    for name in ("static_net", "dynamic_net", "iebins_step"):
        assert g[name]["gflops"] > 0 and g[name]["mbytes"] > 0 and g[name]["params_m"] > 0
    want = g["static_net"]["gflops"] + g["dynamic_net"]["gflops"] + 2 * g["iebins_step"]["gflops"]
    assert r["per_frame"]["gflops"] == pytest.approx(want)
    assert g["iebins_step"]["input_shapes"]["centres"] == [1, 16, 8, 24]
    for target in ("rtx2080ti", "jetson-tx2"):
        for prec in ("fp32", "fp16"):
            p = r["projections"][target][prec]
            assert p["projection"] is True and p["ms"] > p["net_ms"] > 0
            assert p["inputs"]["efficiency"] == 0.2 and p["inputs"]["calls_per_frame"]["iebins_step"] == 2
    tx2, gpu = r["projections"]["jetson-tx2"]["fp32"], r["projections"]["rtx2080ti"]["fp32"]
    assert tx2["net_ms"] > gpu["net_ms"] and tx2["paper"]["ms"] == 61.9 and r["paper"]["gflops"] == 124.7
    assert tx2["cpu_stages"]["ms"] == pytest.approx(4.0 * gpu["cpu_stages"]["ms"])
    assert r["calibration"]["cpu_peak_gflops"] > 0
    pt = r["pytorch"]
    if "--checkpoint" in args:
        assert set(pt["ms"]["fp32"]) == {"static_net", "dynamic_net", "iebins_step"}
        assert pt["ratio"]["fp32"]["static_net"] == pytest.approx(pt["ms"]["fp32"]["static_net"] / pt["ort_ms"]["static_net"])
    else:
        assert "skipped" in pt


def test_bench_save_times_the_pipeline_with_those_outputs(tiny_bundle: Path, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """dimde-bench --save color,video runs the timed pipeline with those outputs (the issue's whole-pipeline
    figure) and reports the writer's time; an unknown kind, or --save with --train, exits 2."""
    import dimde_infer.pipeline as pipeline_mod
    real, seen = pipeline_mod.run_video, []

    def spy(source: Any, out_dir: Any, engine: Any, opts: Any, *a: Any, **kw: Any) -> dict[str, Any]:
        summary = real(source, out_dir, engine, opts, *a, **kw)
        seen.append((opts.save, sorted(p.name for p in Path(out_dir).iterdir())))
        return summary

    monkeypatch.setattr(pipeline_mod, "run_video", spy)
    out = tmp_path / "bench.json"
    res = _invoke(bench_main, ["--bundle", str(tiny_bundle), "--frames", "2", "--warmup", "0", "--iterations", "1",
                               "--save", "color,video", "--json", str(out), "--no-progress", "--no-pytorch"])
    assert res.exit_code == 0, res.output
    assert seen and seen[0][0] == ("color", "video") and {"color", "preview.mp4"} <= set(seen[0][1])
    pl = json.loads(out.read_text())["pipeline"]
    assert pl["save"] == ["color", "video"] and pl["write_ms"]["p50"] > 0
    assert "and --save color,video" in res.output
    bad = _invoke(bench_main, ["--bundle", str(tiny_bundle), "--save", "colour", "--no-progress"])
    assert bad.exit_code == 2 and "unknown --save kind(s) colour" in bad.output
    train = _invoke(bench_main, ["--train", "--save", "color", "--no-progress"])
    assert train.exit_code == 2 and "does not combine with --train" in train.output


def test_bench_iteration_sweep_and_errors(tiny_bundle: Path, tmp_path: Path) -> None:
    out = tmp_path / "sweep.json"
    res = _invoke(bench_main, ["--bundle", str(tiny_bundle), "--frames", "2", "--warmup", "0", "--iterations", "1",
                               "--sweep", "iterations=0,3", "--json", str(out), "--no-progress", "--no-pytorch"])
    assert res.exit_code == 0, res.output
    r = json.loads(out.read_text())
    runs = r["sweep"]["runs"]
    assert [x["iterations"] for x in runs] == [0, 3]
    assert "iebins_1" not in runs[0]["stages"] and "iebins_3" in runs[1]["stages"]
    assert r["pytorch"] == {"skipped": "--no-pytorch"}
    if HAS_ONNX:
        step = r["graphs"]["iebins_step"]["gflops"]
        assert runs[1]["per_frame"]["gflops"] - runs[0]["per_frame"]["gflops"] == pytest.approx(3 * step)
    bad = _invoke(bench_main, ["--bundle", str(tiny_bundle), "--sweep", "size=320x96", "--frames", "1",
                               "--no-progress", "--no-pytorch"])
    assert bad.exit_code == 2 and "--dynamic-size" in bad.output and "Traceback" not in bad.output
    assert _invoke(bench_main, ["--bundle", str(tmp_path / "none"), "--no-progress"]).exit_code == 2
    if HAS_TORCH:
        junk = tmp_path / "junk.ckpt"
        junk.write_bytes(b"not a checkpoint")
        bad = _invoke(bench_main, ["--bundle", str(tiny_bundle), "--checkpoint", str(junk), "--no-progress"])
        assert bad.exit_code == 2 and "junk.ckpt" in bad.output
    assert parse_sweep("size=320x96,640x192") == ("size", [(96, 320), (192, 640)])
    with pytest.raises(DimdeError):
        parse_sweep("depth=3")


# ------------------------------------------------------------------------------------------- eval

def test_eval_synthetic_sequence_cli(tiny_bundle: Path, synth_seq: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    res = _invoke(eval_main, ["--bundle", str(tiny_bundle), "--data", str(synth_seq), "--iterations", "2",
                              "--json", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "synthetic: AbsRel" in res.output
    r = json.loads(out.read_text())
    m = r["results"]["synthetic"]["metrics"]
    assert r["results"]["synthetic"]["frames"] == 6 and m["frames"] == 6
    med = m["scalings"]["median"]
    for region in ("all", "static", "dynamic", "boundary"):
        for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"):
            assert k in med[region]["frame_mean"] and k in med[region]["pixel_weighted"]
    assert med["all"]["pixels"] == med["static"]["pixels"] + med["dynamic"]["pixels"] > 0
    assert 0 < med["all"]["frame_mean"]["abs_rel"] < 10 and 0 <= med["all"]["frame_mean"]["a1"] <= 1
    assert len(m["scale_drift"]["frame_scales"]) == 6


def test_eval_scores_written_outputs(synth_seq: Path, tmp_path: Path) -> None:
    from dimde_synth import read_sequence

    seq = read_sequence(synth_seq)
    npy, png = tmp_path / "npy", tmp_path / "run"
    npy.mkdir()
    for i, d in enumerate(seq.depth):
        np.save(npy / f"{i:06d}.npy", 0.5 * d)                # a scaled but otherwise perfect prediction
        write_depth_png(png / "depth" / f"{i:06d}.png", d)      # dimde-infer layout, depth x 256
    out = tmp_path / "files.json"
    res = _invoke(eval_main, ["--pred", str(npy), "--gt", str(synth_seq), "--json", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    m = json.loads(out.read_text())["files"]["metrics"]
    assert m["scalings"]["median"]["all"]["frame_mean"]["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    assert m["scalings"]["none"]["all"]["frame_mean"]["abs_rel"] == pytest.approx(0.5, rel=1e-5)
    res = _invoke(eval_main, ["--pred", str(png), "--gt", str(synth_seq), "--json", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    m = json.loads(out.read_text())["files"]["metrics"]["scalings"]["none"]["all"]["frame_mean"]
    assert m["abs_rel"] < 2e-3 and m["a1"] == 1.0                # only the 1/256 m quantisation is left
    few = tmp_path / "few"
    few.mkdir()
    np.save(few / "000000.npy", seq.depth[0])
    bad = _invoke(eval_main, ["--pred", str(few), "--gt", str(synth_seq), "--no-progress"])
    assert bad.exit_code == 2 and "error:" in bad.output


def test_eval_ablation_layout(tiny_bundle: Path, tmp_path: Path) -> None:
    out = tmp_path / "abl.json"
    res = _invoke(eval_main, ["--bundle", str(tiny_bundle), "--ablation", "--frames", "2", "--seed", "10000",
                              "--json", str(out), "--markdown", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "| Without IEBins (T = 0) |" in res.output and "| Without both |" in res.output
    r = json.loads(out.read_text())["ablation"]
    assert set(r["table"]) == {"full", "no_iebins", "no_dsa", "neither"} and r["seeds"] == [10000]
    assert r["grow"] is True and "objects grown over their depth" in res.output    # dimde-infer's default
    off = _invoke(eval_main, ["--bundle", str(tiny_bundle), "--ablation", "--frames", "2", "--seed", "10000",
                              "--json", str(out), "--no-grow", "--no-progress"])
    assert off.exit_code == 0 and json.loads(out.read_text())["ablation"]["grow"] is False, off.output
    for row in r["table"].values():
        assert 0 < row["abs_rel"] < 10 and 0 <= row["a1"] <= 1
        assert row["mask_iou"] is None or math.isnan(row["mask_iou"]) or 0 <= row["mask_iou"] <= 1
    assert "| mask IoU |" in res.output and "flow only" in res.output
    assert _invoke(eval_main, ["--no-progress"]).exit_code == 2
    # oracle masks: the engine's mask is the GT mask, so the IoU is 1 wherever an object moves
    res = _invoke(eval_main, ["--bundle", str(tiny_bundle), "--ablation", "--frames", "2", "--seed", "10000",
                              "--json", str(out), "--no-progress", "--masks", "gt"])
    assert res.exit_code == 0, res.output
    iou = json.loads(out.read_text())["ablation"]["table"]["full"]["mask_iou"]
    assert iou == pytest.approx(1.0, abs=0.02)
    bad = _invoke(eval_main, ["--bundle", str(tiny_bundle), "--ablation", "--no-progress", "--masks", "gt",
                              "--motion-depth"])
    assert bad.exit_code == 2 and "does not combine" in bad.output
    gap = _invoke(eval_main, ["--bundle", str(tiny_bundle), "--ablation", "--no-progress", "--motion-depth",
                              "--mask-gap", "2"])
    assert gap.exit_code == 2 and "--mask-gap applies to the flow-only masks" in gap.output


def test_scenario_tables_library(tiny_bundle: Path) -> None:
    from dimde_infer.bundle import load_bundle
    from dimde_measure.evaluate import EvalConfig, markdown_scenarios, run_scenarios

    r = run_scenarios(load_bundle(tiny_bundle), EvalConfig(engine=EngineConfig(iterations=1, threads=1)), seeds=(10_000,),
                      frames=2, variants=("full",), tables=("table8",))
    rows = r["rows"]["table8"]
    assert list(rows) == ["vehicle", "pedestrian", "animal"]
    assert all(rows[s]["full"]["objects"] > 0 for s in rows)       # moving objects were scored
    assert "Object types (paper Table 8)" in markdown_scenarios(r)


def test_oracle_masks_feed_gt_labels_to_the_engine(tiny_bundle: Path) -> None:
    from dimde_infer import DepthEngine, EngineConfig
    from dimde_infer.bundle import load_bundle
    from dimde_measure.evaluate import EvalConfig, oracle_motion, predict_sequence
    from dimde_synth import SynthConfig, generate

    seq = generate(SynthConfig(height=64, width=192, frames=3, seed=5, scenario="vehicle"))
    eng = DepthEngine(load_bundle(tiny_bundle), EngineConfig(threads=1, iterations=0, use_dsa=False,
                                                              motion_depth=False))
    p = eng.prepare(seq.frames[1], prev_bgr=seq.frames[0], K=seq.K)
    assert p.motion is None and p.front is not None      # the road-bounded flow-only path: flow + ego only
    m = oracle_motion(p, seq.dynamic[1], (64, 192))
    assert np.array_equal(m.labels, seq.dynamic[1].astype(np.int32))
    assert sorted(o.label for o in m.objects) == sorted(int(v) for v in np.unique(seq.dynamic[1]) if v)
    # the oracle keeps the pair's flow and ego-motion: those of the mask computed in prepare without the bound
    from dimde_infer.motion import GroundBoundConfig, MotionConfig
    unbounded = DepthEngine(load_bundle(tiny_bundle), EngineConfig(
        threads=1, iterations=0, use_dsa=False, motion=MotionConfig(ground_bound=GroundBoundConfig(enabled=False))))
    q = unbounded.prepare(seq.frames[1], prev_bgr=seq.frames[0], K=seq.K)
    np.testing.assert_array_equal(m.flow, q.motion.flow)
    np.testing.assert_array_equal(m.ego.t, q.motion.ego.t)
    assert np.array_equal(oracle_motion(q, seq.dynamic[1], (64, 192)).flow, q.motion.flow)
    # with DSA off the objects' pixels carry the dynamic net's depth, elsewhere the static depth
    flow_pred = predict_sequence(eng, seq.frames, seq.K)
    gt_pred = predict_sequence(eng, seq.frames, seq.K, gt_labels=seq.dynamic)
    inside = seq.dynamic[1] > 0
    assert inside.any() and not np.allclose(flow_pred[1][inside], gt_pred[1][inside])
    # oracle labels reach DSA as they are: no screening or persistence in between
    from dimde_measure.evaluate import make_engine
    oracle = make_engine(load_bundle(tiny_bundle), EvalConfig(masks="gt", engine=EngineConfig(threads=1)))
    assert not oracle.cfg.screen.enabled and not oracle.cfg.persist.enabled and not oracle.cfg.motion_depth
    assert not oracle.cfg.bonnet.enabled
    own = make_engine(load_bundle(tiny_bundle), EvalConfig(engine=EngineConfig(threads=1, motion_depth=True)))
    assert own.cfg.screen.enabled and own.cfg.persist.enabled and own.cfg.motion_depth
    with pytest.raises(DimdeError, match="masks"):
        EvalConfig(masks="oracle")
    depth_aware = DepthEngine(load_bundle(tiny_bundle), EngineConfig(threads=1, iterations=0, motion_depth=True))
    with pytest.raises(DimdeError, match="flow-only"):     # it would drop the oracle labels silently
        predict_sequence(depth_aware, seq.frames, seq.K, gt_labels=seq.dynamic)


# ------------------------------------------------------------------------------------ real data

def test_decoders_on_hand_made_values(tmp_path: Path) -> None:
    mm = np.array([[1500, 0]], np.uint16)
    stored = ((mm.astype(np.uint32) << 3) | (mm.astype(np.uint32) >> 13)).astype(np.uint16)  # rotate left 3
    assert decode_sun(stored).tolist() == [[1.5, 0.0]]
    d = decode_nyu(np.array([[2047, 1000, 1092]], np.uint16))
    assert d[0, 0] == 0 and d[0, 1] == pytest.approx(351.3 / 92.5) and d[0, 2] == pytest.approx(351.3 / 0.5)
    pgm = tmp_path / "x.pgm"
    pgm.write_bytes(b"P5\n# c\n3 1\n65535\n" + np.array([1, 256, 2047], "<u2").tobytes())
    assert read_pgm16_le(pgm).tolist() == [[1, 256, 2047]]
    calib = {"P2": np.array([[100.0, 0, 50, 0], [0, 100, 20, 0], [0, 0, 1, 0]]), "R0_rect": np.eye(3),
             "Tr_velo_to_cam": np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]])}
    pts = np.array([[10.0, 0, 0, 1], [5.0, 0, 0, 1], [-3.0, 0, 0, 1]], np.float32)  # two on one pixel, one behind
    depth = velodyne_depth(pts, calib, 40, 100)
    assert depth[20, 50] == pytest.approx(5.0) and (depth > 0).sum() == 1   # the nearest point wins
    with pytest.raises(InputError):
        find_frames(tmp_path, "tum")


@pytest.mark.skipif(not DATA.is_dir(), reason="shared/data not present")
def test_real_frames_decode_with_sane_depths() -> None:
    rgbd = DATA / "open3d_rgbd"
    assert detect_formats(rgbd) == ["tum", "nyu", "sun"]
    medians = {}
    for fmt in ("tum", "nyu", "sun"):
        (src,) = find_frames(rgbd, fmt)
        f = load(src)
        valid = f.depth > 0
        assert f.depth.shape == (480, 640) and f.image_bgr.shape == (480, 640, 3)
        assert 0.75 < valid.mean() < 0.97
        medians[fmt] = float(np.median(f.depth[valid]))
        assert f.K[0, 0] == 525.0 and f.K[1, 2] == 239.5
    assert medians["tum"] == pytest.approx(2.4, abs=0.1)
    assert medians["nyu"] == pytest.approx(3.3, abs=0.1)
    assert 1.0 < medians["sun"] < 10.0
    kitti = find_frames(DATA / "kitti_object", "kitti")
    assert [s.name for s in kitti] == ["000000", "000002"]
    for src in kitti:
        f = load(src)
        valid = f.depth > 0
        assert 15_000 < valid.sum() < 25_000                     # ~20k LiDAR points in view
        assert 4.0 < f.depth[valid].min() and f.depth[valid].max() < 80.0
        assert 4.0 < float(np.median(f.depth[valid])) < 80.0
        assert 700 < f.K[0, 0] < 730 and f.protocol.crop == "garg"           # P2 focal length, pixels


@pytest.mark.skipif(not DATA.is_dir(), reason="shared/data not present")
def test_eval_real_frames_cli(tiny_bundle: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "real.json"
    res = _invoke(eval_main, ["--bundle", str(tiny_bundle), "--data", str(DATA / "open3d_rgbd"), "--iterations", "1",
                              "--json", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    r = json.loads(out.read_text())["results"]
    assert set(r) == {"tum", "nyu", "sun"}
    assert r["nyu"]["metrics"]["protocol"]["max_depth"] == 10.0 and r["nyu"]["metrics"]["protocol"]["crop"] == "nyu"
    res = _invoke(eval_main, ["--bundle", str(tiny_bundle), "--data", str(DATA / "kitti_object"), "--iterations", "1",
                              "--json", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    k = json.loads(out.read_text())["results"]["kitti"]
    assert k["frames"] == 2 and k["metrics"]["scalings"]["median"]["all"]["pixels"] > 10_000
    assert k["metrics"]["scalings"]["median"]["boundary"]["frames"] == 0   # sparse LiDAR: no boundary band
    # --camera-height: the metric row says in how many frames a road plane set the scale (here: the
    # first frame's fit is replaced by a plane, the second finds none)
    import dimde_infer.ground as ground_mod
    from dimde_infer.ground import GroundFit

    calls = []

    def one_plane(*args: Any, **kw: Any) -> GroundFit | None:
        calls.append(1)
        return GroundFit(normal=(0.0, 1.0, 0.0), height=2.0, inlier_share=0.5, candidates=100) if len(calls) == 1 else None

    monkeypatch.setattr(ground_mod, "fit_ground", one_plane)
    res = _invoke(eval_main, ["--bundle", str(tiny_bundle), "--data", str(DATA / "kitti_object"), "--iterations", "1",
                              "--camera-height", "1.65", "--json", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert json.loads(out.read_text())["results"]["kitti"]["road_plane"] == {"found": 1, "frames": 2}
    # frame 1: the plane along its road's vanishing point; frame 2: along its own, then free (no plane)
    assert "road plane found in 1 of 2 frames" in res.output and len(calls) == 3


def test_bench_without_onnx_says_so(tiny_bundle: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import dimde_measure.bench as bench

    monkeypatch.setattr(bench, "onnx_available", lambda: False)   # a runtime-only install
    r = bench.run_bench(tiny_bundle, bench.BenchConfig(engine=EngineConfig(iterations=0, threads=1), frames=1, warmup=0))
    assert r["graphs"] == {"note": "FLOPs need `pip install onnx`"}
    assert r["projections"]["note"] == r["graphs"]["note"]
    assert "FLOPs need `pip install onnx`" in bench.text_summary(r) and "FLOPs need" in bench.markdown(r)
    assert r["stages"]["static"]["runs"] == 1 and "iebins_1" not in r["stages"]


def test_a_frame_cropped_to_another_aspect_keeps_its_centre_and_k() -> None:
    from dimde_measure.gt_formats import GTFrame, crop_to_aspect
    from dimde_measure.metrics import MetricsConfig, crop_mask
    h, w = 375, 1242
    yy, xx = np.mgrid[0:h, 0:w]
    depth = (1.0 + xx + 1000.0 * yy).astype(np.float32)               # each pixel names its own place
    image = np.zeros((h, w, 3), np.uint8)
    k = np.array([[721.5, 0.0, 609.6], [0.0, 721.5, 172.9], [0.0, 0.0, 1.0]])
    # KITTI's Garg band is cut on the full frame: the cut frame keeps exactly its pixels, with no crop of its own
    garg = crop_to_aspect(GTFrame("kitti", "x", image, depth, k, MetricsConfig(crop="garg")), 16 / 9)
    x0 = (w - 667) // 2
    assert garg.protocol.crop == "none"
    assert np.array_equal(garg.depth > 0, crop_mask(h, w, "garg")[:, x0:x0 + 667])
    f = crop_to_aspect(GTFrame("kitti", "x", image, depth, k, MetricsConfig()), 16 / 9)
    assert f.depth.shape == (375, 667) and f.image_bgr.shape == (375, 667, 3)      # the sides trimmed
    assert f.depth[0, 0] == depth[0, x0] and f.depth[-1, -1] == depth[-1, x0 + 666]
    assert f.K[0, 2] == pytest.approx(609.6 - x0) and f.K[1, 2] == pytest.approx(172.9)
    assert f.K[0, 0] == f.K[1, 1] == 721.5                                         # the same camera, cut
    tall = crop_to_aspect(GTFrame("kitti", "x", image, depth, k, MetricsConfig()), 4.0)
    y0 = (h - 310) // 2
    assert tall.depth.shape == (310, 1242) and tall.depth[0, 0] == depth[y0, 0]
    assert tall.K[1, 2] == pytest.approx(172.9 - y0) and tall.K[0, 2] == pytest.approx(609.6)


@pytest.mark.skipif(not DATA.is_dir(), reason="shared/data not present")
def test_eval_aspect_crops_the_real_frames(tiny_bundle: Path, tmp_path: Path) -> None:
    out = tmp_path / "real.json"
    base = ["--bundle", str(tiny_bundle), "--data", str(DATA / "kitti_object"), "--iterations", "1", "--no-progress"]
    res = _invoke(eval_main, [*base, "--json", str(out)])
    full = json.loads(out.read_text())["results"]["kitti"]["metrics"]["scalings"]["median"]["all"]["pixels"]
    res = _invoke(eval_main, [*base, "--aspect", "16:9", "--json", str(out)])
    assert res.exit_code == 0, res.output
    r = json.loads(out.read_text())
    k = r["results"]["kitti"]
    assert r["aspect"] == pytest.approx(16 / 9) and "centre-cropped to aspect 1.78:1" in k["protocol"]
    assert res.output.startswith("kitti (cropped to 1.78:1): AbsRel")                   # the text line says so too
    assert 0.3 * full < k["metrics"]["scalings"]["median"]["all"]["pixels"] < 0.8 * full   # the sides' points gone
    from dimde_cli.eval import _aspect
    assert (_aspect("1.78"), _aspect("3"), _aspect(" 4 : 3 ")) == (1.78, 3.0, pytest.approx(4 / 3))
    for bad in ("0:9", "16:0", "wide", "1:2:3", "-1", "-16:-9", "nan", "inf:1", "16:", ""):
        res = _invoke(eval_main, [*base, "--aspect", bad])
        assert res.exit_code == 2 and res.output.count("\n") == 1 and "--aspect" in res.output, (bad, res.output)
    res = _invoke(eval_main, [*base, "--aspect", "1e5"])                  # a 1-pixel crop: refused
    assert res.exit_code == 2 and res.output.count("\n") == 1 and "pixels a side" in res.output, res.output
    res = _invoke(eval_main, ["--ablation", "--aspect", "16:9"])           # nothing real to crop
    assert res.exit_code == 2 and "--aspect crops the real frames" in res.output, res.output
    for flag in (["--fit", "squash"], ["--dsa-everywhere"], ["--no-dsa"]):        # outputs already written
        res = _invoke(eval_main, ["--flicker", "/nonexistent", *flag])
        assert res.exit_code == 2 and res.output.count("\n") == 1 and "sets up the engine" in res.output, res.output
    for args, says in ((["--data", ""], "--data needs a folder"), ([*base, "--json", " "], "--json needs a file name")):
        res = _invoke(eval_main, args)
        assert res.exit_code == 2 and res.output.count("\n") == 1 and says in res.output, res.output
