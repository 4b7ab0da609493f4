"""Fault suite (issue: nothing lost, no one in): every case ends in one `error:` line and exit 2, no
traceback, and every file that is not the run's own output byte-identical."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from dimde_cli.infer import main as infer_main
from dimde_infer.runfolder import RunLock

from conftest import assert_one_line_error


def _infer(*args: Any) -> Any:
    return CliRunner().invoke(infer_main, [str(a) for a in args], catch_exceptions=False)


def _hashes(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and not p.is_symlink()}


@pytest.fixture
def rgbd(tmp_path: Path) -> Path:
    """An RGB-D dataset laid out as ds/color/000000.png ... and ds/depth/000000.png ..."""
    ds = tmp_path / "ds"
    rng = np.random.default_rng(0)
    for kind in ("color", "depth"):
        (ds / kind).mkdir(parents=True)
    for i in range(4):
        cv2.imwrite(str(ds / "color" / f"{i:06d}.png"), rng.integers(0, 255, (64, 192, 3), dtype=np.uint8))
        cv2.imwrite(str(ds / "depth" / f"{i:06d}.png"), rng.integers(1, 60000, (64, 192), dtype=np.uint16))
    return ds


@pytest.mark.parametrize("extra", [[], ["--overwrite"], ["--save", "color"]])
def test_input_inside_out_is_refused_and_nothing_changes(tiny_bundle: Path, rgbd: Path, extra: list) -> None:
    before = _hashes(rgbd)
    assert_one_line_error(_infer(rgbd / "color", "--out", rgbd, "--bundle", tiny_bundle, *extra), "lies inside --out")
    assert _hashes(rgbd) == before and not (rgbd / "run.json").exists()


def test_folder_with_foreign_files_is_refused(tiny_bundle: Path, rgbd: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    shutil.copytree(rgbd, out)                 # depth/000000.png ... that no run wrote
    before = _hashes(out)
    for extra in ([], ["--overwrite"], ["--resume"]):
        res = _infer(rgbd / "color", "--out", out, "--bundle", tiny_bundle, *extra)
        assert res.exit_code == 2 and "Traceback" not in res.stderr
        assert _hashes(out) == before


def test_symlinked_output_folder_is_refused(tiny_bundle: Path, rgbd: Path, tmp_path: Path) -> None:
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "000000.png").write_bytes(b"precious")
    out = tmp_path / "out"
    out.mkdir()
    os.symlink(victim, out / "depth")
    assert_one_line_error(_infer(rgbd / "color", "--out", out, "--bundle", tiny_bundle, "--overwrite"), "symbolic link")
    assert (victim / "000000.png").read_bytes() == b"precious" and sorted(os.listdir(victim)) == ["000000.png"]
    link = tmp_path / "linked_out"
    os.symlink(victim, link)
    assert_one_line_error(_infer(rgbd / "color", "--out", link, "--bundle", tiny_bundle), "symbolic link")


def test_a_locked_folder_is_refused_and_a_stale_lock_taken_over(tiny_bundle: Path, rgbd: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    lock = RunLock(out)
    lock.acquire()
    try:
        assert_one_line_error(_infer(rgbd / "color", "--out", out, "--bundle", tiny_bundle, "--quiet"), "in use")
    finally:
        lock.release()
    (out / ".dimde.lock").write_text("12345\n")      # left by a killed run: no process holds it
    res = _infer(rgbd / "color", "--out", out, "--bundle", tiny_bundle, "--quiet", "--threads", "1")
    assert res.exit_code == 0, res.stderr
    assert not (out / ".dimde.lock").exists() and len(list((out / "depth").glob("*.png"))) == 4


def test_resume_refuses_a_replaced_input(tiny_bundle: Path, tmp_path: Path) -> None:
    video = tmp_path / "clip.avi"

    def write(seed: int) -> None:
        w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (192, 64))
        for f in np.random.default_rng(seed).integers(0, 255, (8, 64, 192, 3), dtype=np.uint8):
            w.write(f)
        w.release()

    write(0)
    out = tmp_path / "out"
    assert _infer(video, "--out", out, "--bundle", tiny_bundle, "--quiet", "--max-frames", "3",
                  "--threads", "1").exit_code == 0
    run = json.loads((out / "run.json").read_text())
    assert len(run["run_id"]) == 32 and run["input_fingerprint"]["kind"] == "file"
    before = _hashes(out)
    write(1)                                          # same path, other content
    assert_one_line_error(_infer(video, "--out", out, "--bundle", tiny_bundle, "--resume"), "not the same file")
    assert _hashes(out) == before


@pytest.mark.parametrize("path, value, needle", [
    (("input_size", "height"), 0, "input_size"), (("input_size", "height"), 33, "input_size"),
    (("iebins", "n_bins"), 0, "n_bins"), (("normalize", "mean"), [0.4, 0.4], "normalize.mean"),
    (("normalize", "std"), [0.2, 0.0, 0.2], "normalize.std"), (("depth_range", "d_min"), -1.0, "depth_range"),
    (("depth_range", "d_min"), 500.0, "depth_range"), (("iebins", "kappa"), float("nan"), "kappa"),
    (("iebins", "stride"), 0, "stride"), (("intrinsics_norm",), [[1, 0], [0, 1]], "intrinsics_norm"),
])
def test_bad_manifest_values_are_one_line_errors(tiny_bundle: Path, rgbd: Path, tmp_path: Path,
                                                 path: tuple, value: Any, needle: str) -> None:
    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, bundle)
    m = json.loads((bundle / "manifest.json").read_text())
    node = m
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    (bundle / "manifest.json").write_text(json.dumps(m))
    out = tmp_path / "out"
    assert_one_line_error(_infer(rgbd / "color", "--out", out, "--bundle", bundle), needle)
    assert not out.exists()                           # refused before any output


class _Evil:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):  # noqa: ANN204
        return (os.mkdir, (self.marker,))


@pytest.mark.torch
def test_no_command_runs_code_from_a_checkpoint(tmp_path: Path, tiny_bundle: Path) -> None:
    torch = pytest.importorskip("torch")
    from dimde_cli.bench import main as bench_main
    from dimde_cli.export import main as export_main
    from dimde_cli.train import main as train_main

    marker = tmp_path / "ran"
    evil = tmp_path / "evil.pt"
    torch.save({"format": "dimde-checkpoint/1", "config": {}, "x": _Evil(str(marker))}, evil)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    shutil.copy(evil, run_dir / "ckpt_last.pt")
    seq = tmp_path / "frames"
    seq.mkdir()
    for i in range(3):
        cv2.imwrite(str(seq / f"{i}.png"), np.full((64, 96, 3), 40 * i, np.uint8))
    for cmd, args in ((export_main, [evil, "--out", tmp_path / "b"]),
                      (bench_main, ["--bundle", tiny_bundle, "--checkpoint", evil, "--frames", "1"]),
                      (train_main, ["--data", seq, "--out", run_dir, "--resume", "--steps", "1", "--quiet"])):
        res = CliRunner().invoke(cmd, [str(a) for a in args], catch_exceptions=False)
        assert_one_line_error(res, "objects other than tensors")
        assert not marker.exists()


def test_os_errors_are_one_line(tmp_path: Path, tiny_bundle: Path) -> None:
    from dimde_cli.eval import main as eval_main

    folder = tmp_path / "a_folder.json"
    folder.mkdir()
    res = CliRunner().invoke(eval_main, ["--flicker", str(tmp_path), "--json", str(folder)],
                             catch_exceptions=False)
    assert res.exit_code == 2 and "Traceback" not in res.stderr
    depth = tmp_path / "depth"
    depth.mkdir()
    for i in range(2):
        cv2.imwrite(str(depth / f"{i:06d}.png"), np.full((8, 8), 2560, np.uint16))
    assert_one_line_error(CliRunner().invoke(eval_main, ["--flicker", str(tmp_path), "--json", str(folder)],
                                       catch_exceptions=False), "a_folder.json")


def test_a_fake_static_net_fails_the_smoke_test_before_any_output(tiny_bundle: Path, rgbd: Path,
                                                                  tmp_path: Path) -> None:
    import onnx
    from onnx import TensorProto, helper

    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, bundle)
    # right input and output names, wrong maths: every output is the 3-channel image itself
    outs = ["disp", "depth", "depth_lr", "context", "hidden0"]
    graph = helper.make_graph(
        [helper.make_node("Identity", ["image"], [o]) for o in outs], "fake",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, "height", "width"])],
        [helper.make_tensor_value_info(o, TensorProto.FLOAT, [1, 3, "height", "width"]) for o in outs])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.save(model, str(bundle / "static_net.onnx"))
    m = json.loads((bundle / "manifest.json").read_text())
    m["graphs"]["static_net"]["sha256"] = hashlib.sha256((bundle / "static_net.onnx").read_bytes()).hexdigest()
    m["graphs"]["static_net"]["size_bytes"] = (bundle / "static_net.onnx").stat().st_size
    (bundle / "manifest.json").write_text(json.dumps(m))
    out = tmp_path / "out"
    assert_one_line_error(_infer(rgbd / "color", "--out", out, "--bundle", bundle))
    assert not out.exists()


def test_a_text_file_is_not_a_video(tiny_bundle: Path, tmp_path: Path) -> None:
    text = tmp_path / "LICENSE.txt"
    text.write_text("Permission is hereby granted, free of charge, to any person obtaining a copy\n" * 40)
    out = tmp_path / "out"
    assert_one_line_error(_infer(text, "--out", out, "--bundle", tiny_bundle), "a text file, not a video")
    assert not out.exists()


@pytest.mark.parametrize("module", ["infer", "eval", "batch", "bench", "export", "synth", "train"])
def test_usage_errors_are_one_line(module: str) -> None:
    import importlib

    if module in ("train", "export"):
        pytest.importorskip("torch")
    main = importlib.import_module(f"dimde_cli.{module}").main
    runner = CliRunner()
    assert_one_line_error(runner.invoke(main, ["--no-such-option"]), "No such option", f"(see dimde-{module} --help)")
    ok = runner.invoke(main, ["-h"])
    assert ok.exit_code == 0 and "Usage:" in ok.output


@pytest.mark.parametrize("k, needle", [("100,100,-5000,1e300", "beyond"), ("100,100,-5000,20", "far outside"),
                                      ("1e-300,1e-300,5,5", "field of view of 180.0"),
                                      ("100000,100000,5,5", "horizontal field of view of 0.1"),
                                      ("10,1e5,5,5", "vertical field of view")])
def test_wild_intrinsics_are_refused_before_any_output(tiny_bundle: Path, rgbd: Path, tmp_path: Path,
                                                       k: str, needle: str) -> None:
    out = tmp_path / "out"
    res = _infer(rgbd / "color", "--out", out, "--bundle", tiny_bundle, "--intrinsics", k, "--save", "ply")
    assert_one_line_error(res, needle)
    assert not out.exists()


@pytest.mark.parametrize("record", ["[]", '{"colour_range": {"lo": 1, "hi": 2, "extra": 3}}'])
def test_a_malformed_run_record_on_resume_is_one_line(tiny_bundle: Path, rgbd: Path, tmp_path: Path,
                                                      record: str) -> None:
    out = tmp_path / "out"
    args = [rgbd / "color", "--out", out, "--bundle", tiny_bundle, "--threads", "1", "--save", "color"]
    assert _infer(*args).exit_code == 0
    run = json.loads((out / "run.json").read_text())
    if record.startswith("{"):
        run["colour_range"] = json.loads(record)["colour_range"]
        (out / "run.json").write_text(json.dumps(run))
    else:
        (out / "run.json").write_text(record)
    before = _hashes(out)
    assert_one_line_error(_infer(*args, "--resume"), "--resume")
    assert _hashes(out) == before                        # nothing touched


def test_eval_without_a_valid_ground_truth_pixel_is_an_error(tmp_path: Path) -> None:
    from dimde_cli.eval import main as eval_main

    for d, v in (("pred", 2560), ("gt", 0)):
        (tmp_path / d).mkdir()
        cv2.imwrite(str(tmp_path / d / "000000.png"), np.full((20, 30), v, np.uint16))
    res = CliRunner().invoke(eval_main, ["--pred", str(tmp_path / "pred"), "--gt", str(tmp_path / "gt"),
                                         "--no-progress"])
    assert_one_line_error(res, "no valid ground-truth pixel")


@pytest.mark.parametrize("flag, value", [("--end", "inf"), ("--start", "inf"), ("--end", "nan")])
def test_infinite_start_or_end_is_a_one_line_error_before_any_output(tiny_bundle: Path, synth_seq: Path,
                                                                      tmp_path: Path, flag: str, value: str) -> None:
    """--end inf once reached int(round(inf * fps)) (an OverflowError traceback); dimde-batch also left
    its --out folder behind. Both now refuse it when the options are read."""
    from dimde_cli.batch import main as batch_main

    out = tmp_path / "out"
    assert_one_line_error(_infer(synth_seq / "video.mp4", "--out", out, "--bundle", tiny_bundle, flag, value),
                          "finite")
    assert not out.exists()
    res = CliRunner().invoke(batch_main, [str(synth_seq / "video.mp4"), "--out", str(out), "--bundle",
                                          str(tiny_bundle), flag, value], catch_exceptions=False)
    assert_one_line_error(res, "finite")
    assert not out.exists()


@pytest.mark.parametrize("args, needle", [(["--seed", ","], "no seed"), (["--seed", " "], "no seed"),
                                          (["--frames", "100000"], "--frames")])
def test_eval_refuses_no_seed_and_huge_sequences(args: list, needle: str) -> None:
    """`--seed ,` scored nothing and exited 0; `--frames 10**20` grew without bound (20 GB in 10 min)."""
    from dimde_cli.eval import main as eval_main

    res = CliRunner().invoke(eval_main, ["--ablation", "--no-progress", *args], catch_exceptions=False)
    assert_one_line_error(res, needle)
