"""dimde-batch: one run folder per input, byte-identical to dimde-infer, failures reported, resume."""
from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from dimde_cli.batch import main as batch_main
from dimde_cli.infer import main as infer_main
from dimde_infer.batch import job_names, plan_jobs


@pytest.fixture(scope="module")
def videos(synth_seq: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """in/a/video.mp4, in/b/video.mp4 (same name, other folder), in/c.mp4 and a broken in/bad.mp4."""
    root = tmp_path_factory.mktemp("batch") / "in"
    for sub in ("a", "b"):
        (root / sub).mkdir(parents=True)
        shutil.copy(synth_seq / "video.mp4", root / sub / "video.mp4")
    shutil.copy(synth_seq / "video.mp4", root / "c.mp4")
    (root / "bad.mp4").write_bytes(b"not a video")
    return root


def test_colliding_names_get_distinct_stable_folders(videos: Path) -> None:
    inputs = [videos / "a" / "video.mp4", videos / "b" / "video.mp4", videos / "c.mp4"]
    names = job_names(inputs)
    assert len(set(names)) == 3 and names[2] == "c" and all(n.startswith("video-") for n in names[:2])
    assert job_names(inputs) == names                      # stable
    # a folder of videos expands to its videos
    assert [j.name for j in plan_jobs([videos], "/x")] == ["bad", "c"]


def _depths(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((folder / "depth").glob("*.png"))}


@pytest.mark.parametrize("backend", ["none", pytest.param("local", marks=pytest.mark.skipif(
    importlib.util.find_spec("ray") is None, reason="needs the [cluster] extra (Ray)"))])
def test_batch_is_byte_identical_to_infer_and_reports_failures(videos: Path, tiny_bundle: Path, tmp_path: Path,
                                                               backend: str) -> None:
    out = tmp_path / "out"
    inputs = [videos / "a" / "video.mp4", videos / "b" / "video.mp4", videos / "bad.mp4"]
    args = [*map(str, inputs), "--out", str(out), "--bundle", str(tiny_bundle), "--threads", "1",
            "--ray", backend, "--workers", "2", "--quiet"]
    res = CliRunner().invoke(batch_main, args, catch_exceptions=False)
    assert res.exit_code == 2 and "1 of 3 videos failed" in res.stderr and "Traceback" not in res.stderr
    assert "the others are written" in res.stderr
    rows = json.loads((out / "batch.json").read_text())["videos"]
    assert [r["status"] for r in rows] == ["complete", "complete", "failed"]
    single = tmp_path / "single"
    assert CliRunner().invoke(infer_main, [str(inputs[0]), "--out", str(single), "--bundle", str(tiny_bundle),
                                           "--threads", "1", "--quiet"]).exit_code == 0
    ref = _depths(single)
    assert len(ref) == 6 and _depths(out / rows[0]["name"]) == ref
    if backend == "none":
        again = CliRunner().invoke(batch_main, args[:2] + args[3:] + ["--resume"], catch_exceptions=False)
        assert again.exit_code == 0
        rows2 = json.loads((out / "batch.json").read_text())["videos"]
        assert [r["status"] for r in rows2] == ["skipped (complete)", "skipped (complete)"]
        # --resume over a new input too: the new one starts, the complete one is skipped
        fresh = CliRunner().invoke(batch_main, args[:2] + [str(videos / "c.mp4")] + args[3:] + ["--resume"],
                                   catch_exceptions=False)
        assert fresh.exit_code == 0, fresh.stderr
        rows_f = json.loads((out / "batch.json").read_text())["videos"]
        assert [r["status"] for r in rows_f] == ["skipped (complete)", "skipped (complete)", "complete"]
        # a complete folder made with other settings is refused, not reported complete
        changed = CliRunner().invoke(batch_main, args[:2] + args[3:] + ["--resume", "--no-persist"],
                                     catch_exceptions=False)
        assert changed.exit_code == 2
        rows3 = json.loads((out / "batch.json").read_text())["videos"]
        assert [r["status"] for r in rows3] == ["failed", "failed"]
        assert "persist.enabled: True in the folder, False now" in rows3[0]["error"]


def test_batch_takes_start_and_end_as_dimde_infer_does(videos: Path, tiny_bundle: Path, tmp_path: Path) -> None:
    """--start / --end are run options of both commands: the same frames, the same bytes."""
    video = videos / "c.mp4"
    times = ["--start", "0.1", "--end", "0.4"]
    common = ["--bundle", str(tiny_bundle), "--threads", "1", "--quiet", *times]
    assert CliRunner().invoke(batch_main, [str(video), "--out", str(tmp_path / "b"), "--ray", "none",
                                           "--workers", "1", *common], catch_exceptions=False).exit_code == 0
    assert CliRunner().invoke(infer_main, [str(video), "--out", str(tmp_path / "i"), *common],
                              catch_exceptions=False).exit_code == 0
    ref = _depths(tmp_path / "i")
    assert 0 < len(ref) < 6 and "000000.png" not in ref
    assert _depths(tmp_path / "b" / "c") == ref


def test_a_batch_where_every_video_fails_does_not_say_the_others_are_written(videos: Path, tiny_bundle: Path,
                                                                            tmp_path: Path) -> None:
    res = CliRunner().invoke(batch_main, [str(videos / "bad.mp4"), "--out", str(tmp_path / "out"), "--bundle",
                                          str(tiny_bundle), "--threads", "1", "--ray", "none", "--quiet"],
                             catch_exceptions=False)
    assert res.exit_code == 2 and "1 of 1 videos failed" in res.stderr and "the others" not in res.stderr
