"""`dimde-batch`: many videos, one dimde-infer run each, on a local process pool or a Ray cluster.

Thin wrapper over `dimde_infer.batch`; takes the dimde-infer options. Never imports torch.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import click
from tqdm import tqdm

from dimde_cli.common import COMMAND_SETTINGS, debug_option, handle_errors
from dimde_cli.infer import run_options, settings_from
from dimde_infer.atomic import atomic_write_text
from dimde_infer.batch import plan_jobs, run_batch, summary_table
from dimde_infer.errors import DimdeError
from dimde_infer.pipeline import tune_process_for_pipeline


@click.command("dimde-batch", **COMMAND_SETTINGS)
@click.argument("inputs", metavar="INPUT...", nargs=-1, required=True, type=click.Path())
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output folder: one dimde-infer run folder per input, OUT/<name>/.")
@click.option("--ray", "ray_backend", default="none", show_default=True,
              help="none: local process pool; local: start a Ray cluster here; auto: RAY_ADDRESS or the running "
                   "cluster; or a Ray address (ray://host:10001, host:6379).")
@click.option("--workers", type=int, default=2, show_default=True, help="Videos processed at once (actors / processes).")
@click.option("--gpus-per-worker", type=float, default=0.0, show_default=True,
              help="Ray: GPUs each actor asks for (e.g. 1 with --provider cuda).")
@run_options
@debug_option
@handle_errors
def main(inputs: tuple[str, ...], out_dir: str, ray_backend: str, workers: int, gpus_per_worker: float,
         debug: bool, **kw: Any) -> None:
    """Depth for every video of INPUT... (videos, frame folders, folders of videos) into OUT/<name>/,
    each exactly as `dimde-infer INPUT --out OUT/<name>` with the same options writes it."""
    bundle, quiet = kw.pop("bundle"), kw.pop("quiet")
    cfg, opts = settings_from(kw)
    tune_process_for_pipeline()
    jobs = plan_jobs(inputs, out_dir)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    with tqdm(total=len(jobs), unit="video", disable=quiet or not sys.stderr.isatty(), file=sys.stderr,
              desc="videos") as bar:
        rows = run_batch(jobs, bundle, cfg, opts, ray_backend, workers, gpus_per_worker, lambda _r: bar.update(1))
    atomic_write_text(Path(out_dir) / "batch.json", json.dumps({"format": "dimde-batch/1", "backend": ray_backend,
                                                                "workers": workers, "videos": rows}, indent=2) + "\n")
    if not quiet:
        click.echo(summary_table(rows), err=True, nl=False)
    failed = [r for r in rows if r["status"] == "failed"]
    if failed:
        rest = "the others are written, see" if len(failed) < len(rows) else "see"
        raise DimdeError(f"{len(failed)} of {len(rows)} videos failed (first: {failed[0]['name']}: "
                         f"{failed[0].get('error')}); {rest} {Path(out_dir) / 'batch.json'}")


if __name__ == "__main__":
    main()
