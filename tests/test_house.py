"""The house rules the code keeps: the per-frame runtime imports neither the generator, the measurement
wing nor torch; no module grows past 700 lines."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_runtime_imports_no_generator_measurement_or_torch() -> None:
    code = ("import sys, dimde_infer.engine, dimde_infer.pipeline, dimde_infer.motion, dimde_infer.ground, "
            "dimde_infer.runfolder, dimde_cli.infer\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dimde_synth', 'dimde_measure', 'torch')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_no_module_over_700_lines() -> None:
    long = {str(p.relative_to(ROOT)): n for folder in ("dimde_infer", "models", "export", "cli", "measure", "synth")
            for p in (ROOT / folder).rglob("*.py") if (n := len(p.read_text().splitlines())) > 700}
    assert long == {}
