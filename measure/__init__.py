"""Measurement wing: accuracy (evaluate, metrics, gt_formats, flicker), speed (bench, flops) and device
projections (projection). It drives the runtime (`dimde_infer`) and the generator (`dimde_synth`); the
runtime never imports it. No torch."""
