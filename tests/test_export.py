"""dimde-export: checkpoint -> bundle round trip, integrity, determinism, fp16/int8, bad inputs (exit 2)."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from click.testing import CliRunner  # noqa: E402

from dimde_cli.export import main as export_cli  # noqa: E402
from dimde_export import ExportOptions, ParityTolerance, export_bundle  # noqa: E402
from dimde_infer.bundle import create_sessions, load_bundle, sha256_file  # noqa: E402
from dimde_infer.errors import BundleError, DimdeError  # noqa: E402
from dimde_infer.iebins import elastic_update, initial_bins  # noqa: E402
from dimde_models import ModelConfig, build_models, run_iebins  # noqa: E402

pytestmark = pytest.mark.torch
H, W = 64, 192          # export size (pixels)
H2, W2 = 96, 128        # second size for the dynamic-size round trip
T = 3                   # IEBins steps in the round trip
GRAPHS = ("static_net", "dynamic_net", "iebins_step")


def make_checkpoint(path: Path, cfg: ModelConfig, seed: int = 0) -> Path:
    """A checkpoint as documented (docs/ARCHITECTURE.md "Checkpoint") from build_models, weights seeded.

    The IEBins head starts at zero (uniform bins); it gets small random weights here so that the
    probabilities, and thus the parity of the loop, are not trivial.
    """
    torch.manual_seed(seed)
    nets = build_models(cfg)
    with torch.no_grad():
        for p in nets["iebins_head"].parameters():
            if p.dim() > 1 and float(p.abs().sum()) == 0.0:
                p.normal_(0.0, 0.05)
    ckpt = {"format": "dimde-checkpoint/1", "config": cfg.to_dict(), "train_config": {"lr": 1e-4, "epochs": 1},
            "step": 7, "optimizer": {}, "intrinsics_norm": [[0.6, 0.0, 0.5], [0.0, 1.9, 0.5], [0.0, 0.0, 1.0]],
            "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state()},  # as the trainer saves
            "data": [{"path": "seqs/mixed_1000", "generator": {"scenario": "mixed", "seed": 1000}},
                     {"clips": 1, "frames": 40, "triplets": 38}]}
    for name, net in nets.items():
        ckpt[name] = net.state_dict()
    torch.save(ckpt, path)
    return path


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A module-wide scratch folder."""
    return tmp_path_factory.mktemp("export")


@pytest.fixture(scope="module")
def checkpoint(work: Path) -> Path:
    """The 'cpu' preset checkpoint used by most tests."""
    return make_checkpoint(work / "ck.pt", ModelConfig.preset("cpu"))


@pytest.fixture(scope="module")
def bundle_dir(work: Path, checkpoint: Path) -> Path:
    """One dynamic-size export through the CLI, shared by the tests."""
    torch.set_num_threads(1)
    out = work / "bundle"
    res = CliRunner().invoke(export_cli, [str(checkpoint), "--out", str(out), "--height", str(H),
                                          "--width", str(W), "--dynamic-size", "--name", "tiny"])
    assert res.exit_code == 0, res.output
    assert "bundle written" in res.stdout
    return out


def torch_nets(checkpoint: Path) -> dict:
    """The checkpoint's nets rebuilt in eval mode."""
    ck = torch.load(checkpoint, weights_only=False)
    nets = build_models(ModelConfig.from_dict(ck["config"]))
    for name, net in nets.items():
        net.load_state_dict(ck[name])
        net.eval()
    return nets


def ort_loop(sessions: dict, image: np.ndarray, cfg, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Runtime side written out here: static_net.onnx, then NumPy bins around iebins_step.onnx: (D_T, final depth)."""
    _disp, depth, depth_lr, context, hidden = sessions["static_net"].run(None, {"image": image})
    centres, width = initial_bins(depth_lr, cfg)
    d = depth_lr
    for _ in range(iterations):
        _p, d, sigma, hidden = sessions["iebins_step"].run(None, {"context": context, "hidden": hidden,
                                                                  "centres": centres})
        centres, width = elastic_update(d, sigma, width, cfg)
    ratio = cv2.resize((d / depth_lr)[0, 0], (depth.shape[3], depth.shape[2]), interpolation=cv2.INTER_LINEAR)
    return d, depth * ratio[None, None]


def rel(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| / max |b|."""
    return float(np.abs(a - b).max() / (np.abs(b).max() + 1e-6))


def listing(folder: Path) -> set[str]:
    """Names in a folder (hidden temp folders included)."""
    return {p.name for p in folder.iterdir()}


# ------------------------------------------------------------------------------------ round trip

def test_round_trip_at_two_sizes_matches_torch_loop(bundle_dir: Path, checkpoint: Path) -> None:
    bundle = load_bundle(bundle_dir)
    sessions = create_sessions(bundle, provider="cpu", threads=1)
    nets = torch_nets(checkpoint)
    cfg = bundle.iebins_config()
    rng = np.random.default_rng(3)
    for h, w in ((H, W), (H2, W2)):
        image = rng.standard_normal((1, 3, h, w)).astype(np.float32)
        d_ort, final_ort = ort_loop(sessions, image, cfg, T)
        with torch.no_grad():
            out = nets["static_net"](torch.from_numpy(image))
            ref = run_iebins(nets["iebins_head"], out["context"], out["hidden0"], out["depth_lr"], out["depth"], T, cfg)
        assert final_ort.shape == (1, 1, h, w)
        assert rel(d_ort, ref["depth_lr_final"].numpy()) < 1e-4
        assert rel(final_ort, ref["depth"].numpy()) < 1e-4
        # the refinement changed something: the loop is not the identity on the static depth
        assert rel(ref["depth"].numpy(), out["depth"].numpy()) > 1e-4
        mask = np.zeros((1, 1, h, w), np.float32)
        mask[..., h // 4:h // 2, w // 4:w // 2] = 1
        motion = np.concatenate([rng.standard_normal((1, 2, h, w)).astype(np.float32) * mask, mask], axis=1)
        dyn = sessions["dynamic_net"].run(None, {"image": image * mask, "motion": motion})[1]
        with torch.no_grad():
            dyn_ref = nets["dynamic_net"](torch.from_numpy(image * mask), torch.from_numpy(motion))["depth"].numpy()
        assert rel(dyn, dyn_ref) < 1e-4


def test_manifest_and_graph_metadata(bundle_dir: Path, checkpoint: Path) -> None:
    m = load_bundle(bundle_dir).manifest
    ck = torch.load(checkpoint, weights_only=False)
    assert m.name == "tiny" and m.dynamic_size and (m.input_size.height, m.input_size.width) == (H, W)
    assert m.opset == 13 and dict(m.precision) == {g: "fp32" for g in GRAPHS}
    assert m.training["config"] == ck["config"] and m.training["step"] == 7
    assert m.training["data"] == ck["data"]          # the training data is recorded in the manifest
    assert [list(r) for r in m.intrinsics_norm] == ck["intrinsics_norm"]
    assert m.iebins.n_bins == 16 and m.iebins.stride == 8 and m.flow_scale == 10.0
    assert m.graphs["static_net"].inputs[0].shape == (1, 3, "height", "width")
    assert m.graphs["iebins_step"].outputs[0].shape == (1, 16, "h", "w")
    assert m.parity["sizes"] == [f"{W}x{H}", f"{W2}x{H2}"]
    assert m.parity["precision"] == "fp32" and 0 <= m.parity["worst"]["max_rel"] < 1e-4
    for size in m.parity["sizes"]:
        res = m.parity["results"][size]
        assert set(res) == {*GRAPHS, "loop"}
        assert res["iebins_step"]["frame"]["prob"]["max_abs"] < 1e-4
        assert res["loop"]["frame"]["iterations"] == ModelConfig.preset("cpu").default_iterations
    times = m.export["time_s"]
    assert times["total"] >= times["graphs"] + times["parity"] > 0
    from dimde_models.summary import summarize
    rows = {r["net"]: r for r in summarize(ModelConfig.preset("cpu"), H, W)}
    for g in GRAPHS:
        info = m.graphs[g]
        assert info.params == rows[g]["params"] and info.gflops == pytest.approx(rows[g]["gflops"], rel=1e-3)
        assert info.size_bytes == (bundle_dir / info.file).stat().st_size
        model = onnx.load(str(bundle_dir / info.file))
        props = {p.key: p.value for p in model.metadata_props}
        assert props["dimde.format"] == "dimde-bundle/1" and props["dimde.graph"] == g
        assert props["dimde.n_bins"] == "16" and float(props["dimde.kappa"]) == m.iebins.kappa
        assert float(props["dimde.d_max"]) == m.depth_range.d_max and props["dimde.input_width"] == str(W)
        assert model.opset_import[0].version == 13
        onnx.checker.check_model(model)


def test_tampered_graph_and_wrong_version_refused(bundle_dir: Path, tmp_path: Path) -> None:
    copy = Path(shutil.copytree(bundle_dir, tmp_path / "b"))
    data = bytearray((copy / "dynamic_net.onnx").read_bytes())
    data[1000] ^= 0xFF
    (copy / "dynamic_net.onnx").write_bytes(bytes(data))
    with pytest.raises(BundleError, match=r"dynamic_net\.onnx: sha256"):
        load_bundle(copy)
    copy2 = Path(shutil.copytree(bundle_dir, tmp_path / "c"))
    man = json.loads((copy2 / "manifest.json").read_text())
    man["format"] = "dimde-bundle/0"
    (copy2 / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(BundleError, match="format version 'dimde-bundle/0'"):
        load_bundle(copy2)


def test_deterministic_export_replaces_bundle_with_force(bundle_dir: Path, checkpoint: Path, tmp_path: Path) -> None:
    target = Path(shutil.copytree(bundle_dir, tmp_path / "again"))
    (target / "manifest.json").write_text(
        (target / "manifest.json").read_text().replace('"name": "tiny"', '"name": "old"'))
    args = [str(checkpoint), "--out", str(target), "--height", str(H), "--width", str(W), "--dynamic-size",
            "--name", "tiny"]
    res = CliRunner().invoke(export_cli, args)
    assert res.exit_code == 2 and "already exists" in res.stderr and "--force" in res.stderr
    res = CliRunner().invoke(export_cli, args + ["--force"])
    assert res.exit_code == 0, res.output
    for g in GRAPHS:
        assert (target / f"{g}.onnx").read_bytes() == (bundle_dir / f"{g}.onnx").read_bytes(), g
    assert load_bundle(target).name == "tiny"
    assert listing(tmp_path) == {"again"}  # no temp or old folders left


def test_parity_failure_writes_nothing_and_keeps_old_bundle(bundle_dir: Path, checkpoint: Path, tmp_path: Path) -> None:
    target = Path(shutil.copytree(bundle_dir, tmp_path / "keep"))
    before = {p.name: sha256_file(p) for p in target.iterdir()}
    opts = ExportOptions(height=32, width=64, force=True, tolerance=ParityTolerance(fp32=1e-12, rounding_factor=0.0))
    with pytest.raises(DimdeError, match=r"parity check failed: 64x32/\w+/.+ is off by .* limit 1.00e-12 for fp32"):
        export_bundle(checkpoint, target, opts)
    assert {p.name: sha256_file(p) for p in target.iterdir()} == before
    assert listing(tmp_path) == {"keep"}


# ------------------------------------------------------------------------------ lower precision

def test_fp16_bundle(checkpoint: Path, tmp_path: Path) -> None:
    out = export_bundle(checkpoint, tmp_path / "f16", ExportOptions(height=32, width=64, precision="fp16"))
    b = load_bundle(out)
    assert dict(b.manifest.precision) == {g: "fp16" for g in GRAPHS}
    assert 0 < b.manifest.parity["worst"]["max_rel"] < 1e-2
    model = onnx.load(str(out / "static_net.onnx"))
    assert any(t.data_type == onnx.TensorProto.FLOAT16 for t in model.graph.initializer)
    assert model.graph.input[0].type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    assert all(o.type.tensor_type.elem_type == onnx.TensorProto.FLOAT for o in model.graph.output)
    depth = create_sessions(b, "cpu")["static_net"].run(None, {"image": np.zeros((1, 3, 32, 64), np.float32)})[1]
    assert depth.dtype == np.float32 and np.all(np.isfinite(depth))


def test_int8_bundle_calibrated_on_a_folder(checkpoint: Path, tmp_path: Path) -> None:
    from dimde_synth import SynthConfig, generate

    frames = tmp_path / "frames"
    frames.mkdir()
    for i, f in enumerate(generate(SynthConfig(height=48, width=96, frames=3, seed=1)).frames):
        cv2.imwrite(str(frames / f"{i:03d}.png"), f)
    res = CliRunner().invoke(export_cli, [str(checkpoint), "--out", str(tmp_path / "q"), "--height", "32",
                                          "--width", "64", "--int8", "--calibration", str(frames)])
    assert res.exit_code == 0, res.output
    m = load_bundle(tmp_path / "q").manifest
    assert dict(m.precision) == {g: "int8" for g in GRAPHS}
    err = m.parity["int8_depth_error"]
    assert 0 <= err["median_rel"] <= err["p99_rel"] < 0.5 and err["frames"] == 3
    assert m.export["calibration"]["source"] == str(frames) and m.export["calibration"]["frames"] == 3
    model = onnx.load(str(tmp_path / "q" / "static_net.onnx"))
    ops = {n.op_type for n in model.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    assert "int8 depth error vs fp32" in res.stdout


# ----------------------------------------------------------------------------------- bad inputs

def _assert_user_error(args: list[str], expect: str, watch: Path) -> None:
    """CLI exits 2 with one `error: ...` line containing `expect`, and `watch` holds no new entries."""
    before = listing(watch)
    res = CliRunner().invoke(export_cli, args)
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0], res.stderr
    assert "Traceback" not in res.output
    assert listing(watch) == before


def test_bad_inputs_exit_2_and_leave_nothing(checkpoint: Path, tmp_path: Path) -> None:
    d = tmp_path
    _assert_user_error([str(d / "nothing.pt")], "no such file", d)
    (d / "adir.pt").mkdir()
    _assert_user_error([str(d / "adir.pt")], "not a file", d)
    (d / "text.pt").write_text("hello, not a checkpoint\n")
    _assert_user_error([str(d / "text.pt")], "is not a torch checkpoint", d)
    cfg = ModelConfig.preset("cpu")
    torch.save({"format": "dimde-checkpoint/1", "config": cfg.to_dict()}, d / "nonets.pt")
    _assert_user_error([str(d / "nonets.pt")], "checkpoint is missing static_net, dynamic_net, iebins_head", d)
    full = torch.load(checkpoint, weights_only=False)
    torch.save({k: v for k, v in full.items() if k != "config"}, d / "nocfg.pt")
    _assert_user_error([str(d / "nocfg.pt")], "checkpoint is missing config", d)
    other = dict(full, config=cfg.replace(decoder_channels=(8, 16, 24, 48, 128)).to_dict())
    torch.save(other, d / "shapes.pt")
    _assert_user_error([str(d / "shapes.pt")], "but the config builds", d)
    _assert_user_error([str(checkpoint), "--out", str(d / "o"), "--height", "100"], "multiples of 32", d)
    (d / "busy").mkdir()
    (d / "busy" / "notes.txt").write_text("mine")
    _assert_user_error([str(checkpoint), "--out", str(d / "busy")], "exists and is not a model bundle", d)
    assert (d / "busy" / "notes.txt").read_text() == "mine"
    _assert_user_error([str(checkpoint), "--out", str(checkpoint.parent), "--force"], "refusing to write", d)
    _assert_user_error([str(checkpoint), "--fp16", "--int8", "--out", str(d / "o")], "exclude each other", d)
    _assert_user_error([str(checkpoint), "--calibration", str(d), "--out", str(d / "o")], "only used with --int8", d)


def test_no_write_permission(checkpoint: Path, tmp_path: Path) -> None:
    if os.geteuid() != 0:
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o555)
        out, watch = locked / "b", locked
    elif Path("/sys").is_dir():  # root ignores file modes; sysfs refuses new folders even to root
        out, watch = Path("/sys/dimde_test_bundle"), Path("/sys")
    else:  # pragma: no cover
        pytest.skip("no unwritable folder available")
    try:
        _assert_user_error([str(checkpoint), "--out", str(out), "--height", "32", "--width", "64"],
                           "no write permission", watch)
    finally:
        if os.geteuid() != 0:
            (tmp_path / "locked").chmod(0o755)


def test_parity_tolerance_option(checkpoint: Path, tmp_path: Path) -> None:
    """--parity-tol sets the gate (recorded in the manifest); a zero or negative one is a usage error."""
    out = tmp_path / "tol"
    res = CliRunner().invoke(export_cli, [str(checkpoint), "--out", str(out), "--height", "32", "--width", "64",
                                          "--parity-tol", "3e-4"])
    assert res.exit_code == 0, res.output
    assert load_bundle(out).manifest.parity["tolerance"] == pytest.approx(3e-4)
    res = CliRunner().invoke(export_cli, [str(checkpoint), "--out", str(tmp_path / "bad"), "--parity-tol", "0"])
    assert res.exit_code == 2 and not (tmp_path / "bad").exists()
