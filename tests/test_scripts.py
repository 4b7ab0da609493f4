"""The shipped scripts parse, and the ones that take arguments refuse bad ones in one line with exit 2."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="no bash")


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", *args], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("script", sorted(p.name for p in SCRIPTS.glob("*.sh")))
def test_every_script_parses(script: str) -> None:
    res = _run("-n", str(SCRIPTS / script))
    assert res.returncode == 0, res.stderr


@pytest.mark.parametrize("script", ["compare_checkpoints.sh", "measure_default.sh", "render_bent_tune.sh",
                                    "train_speed_baseline.sh"])
def test_a_script_without_its_arguments_prints_its_usage(script: str) -> None:
    res = _run(str(SCRIPTS / script))
    assert res.returncode == 2 and res.stderr.startswith("usage:"), (res.returncode, res.stderr)


@pytest.mark.parametrize("args, says", [
    (["--help"], "usage:"),
    (["nope-not-a-commit"], "is not a commit"),
    (["HEAD", "x"], "positive integers"),
    (["HEAD", "1", "1", "5"], "more than 10"),
    (["HEAD"], "has measure/"),                     # today's layout is not the one the script links
])
def test_the_speed_baseline_refuses_bad_arguments_before_any_work(args: list[str], says: str) -> None:
    if shutil.which("dimde-train") is None or shutil.which("git") is None or not (SCRIPTS.parent / ".git").exists():
        pytest.skip("needs dimde-train installed and a git checkout")
    res = _run(str(SCRIPTS / "train_speed_baseline.sh"), *args)
    assert res.returncode == 2 and says in res.stderr and res.stdout == "", (res.returncode, res.stderr)
