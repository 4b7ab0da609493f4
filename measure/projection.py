"""Latency PROJECTIONS (not measurements) to deployment targets with a roofline model.

Per graph: ms = max(FLOPs / (peak x efficiency), bytes / bandwidth), FP32 or FP16 (FP16 doubles
the peak of the targets below and halves the bytes of floating-point tensors).
End to end per frame: static_net + dynamic_net (assumed to run on every frame: the worst case) +
T x iebins_step, plus the non-net stages (decode, preprocess, flow, mask, DSA, upsample, write) measured on this CPU and multiplied by the target's assumed CPU slowdown, or "not projected"
when the target has none. Launch overheads, host-device copies and engine build are not modelled.
That sum is the latency of one frame. `dimde-infer` runs five threads (decode; prepare = preprocess,
flow and ego-motion; nets + IEBins + DSA; finish = the source-size mask and composite, the 'upsample'
stage; write), so on a target with at least five CPU cores (the TX2 has six) frames leave at the pace
of the slowest thread: the "pipelined" interval = max over threads of that thread's projected ms; the
per-thread figures are in the result. The mask test runs on the nets thread where it needs the static
net's depth (the road bound's plane, the depth gate, `--motion-depth`: `mask_on_nets=True`, the
default engine's case) and in the prepare thread otherwise (`--no-road-bound`).
The IEBins bin arithmetic (NumPy, between steps) is timed inside each `iebins_<t>` stage and so is
replaced by the projected graph time, not scaled by the CPU slowdown (an optimistic simplification).

Efficiency: the default is the FastDepth figure of ANCHORS.md (0.74 GFLOPs in 5.6 ms on a TX2 =
132 GFLOP/s = 20 % of its 0.67 TFLOP/s FP32 peak), used for both targets and both precisions.
`calibrate_cpu` gives a cross-check: the fraction of this CPU's own peak (measured by a NumPy float32
matmul) that the graphs reach under onnxruntime, FLOPs / (peak x measured ms), the same definition.
Every result carries its inputs, and the paper's figures (38.2 ms RTX 2080 Ti, 61.9 ms TX2,
124.7 GFLOPs) are shown beside it.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from dimde_measure.flops import GraphCost

PRECISIONS = ("fp32", "fp16")
NET_GRAPHS = ("static_net", "dynamic_net", "iebins_step")
# which dimde-infer thread runs each non-net stage (any other stage runs beside the nets)
# ("mask" runs beside the nets where it needs the static depth, else in "prepare")
STAGE_THREAD = {"decode": "decode", "preprocess": "prepare", "flow": "prepare", "upsample": "finish",
                "write": "write"}


def pipelined_ms(net_ms: float, scaled_stage_ms: dict[str, float],
                 mask_on_nets: bool = True) -> tuple[float, dict[str, float]]:
    """Frame interval (ms) of the threaded pipeline = its slowest thread; and every thread's ms."""
    threads = {"decode": 0.0, "prepare": 0.0, "nets": net_ms, "finish": 0.0, "write": 0.0}
    where = STAGE_THREAD if mask_on_nets else {**STAGE_THREAD, "mask": "prepare"}
    for stage, ms in scaled_stage_ms.items():
        threads[where.get(stage, "nets")] += ms
    return max(threads.values()), threads


@dataclass(frozen=True)
class Target:
    """A deployment target: peaks (TFLOP/s), memory bandwidth (GB/s), assumed CPU slowdown vs this CPU."""

    name: str
    label: str
    fp32_tflops: float
    fp16_tflops: float
    bandwidth_gbs: float
    cpu_slowdown: float | None
    cpu_note: str
    paper_ms: float


# DESIGN.md "Deployment targets for latency reporting"
TARGETS: dict[str, Target] = {
    "rtx2080ti": Target(
        name="rtx2080ti", label="NVIDIA RTX 2080 Ti (Turing, 4352 CUDA cores, 1545 MHz boost)",
        fp32_tflops=13.4, fp16_tflops=26.9, bandwidth_gbs=616.0, cpu_slowdown=1.0,
        cpu_note="host CPU of a desktop GPU assumed as fast as this CPU (factor 1.0, an assumption); "
                 "FP16 peak without tensor cores (~108 TFLOP/s with them, FP16 accumulate)",
        paper_ms=38.2),
    "jetson-tx2": Target(
        name="jetson-tx2", label="NVIDIA Jetson TX2 (Pascal, 256 CUDA cores, 1.3 GHz)",
        fp32_tflops=0.67, fp16_tflops=1.33, bandwidth_gbs=59.7, cpu_slowdown=4.0,
        cpu_note="4x Cortex-A57 @ 2.0 GHz + 2x Denver2: assumed 4x slower than this x86 CPU on the "
                 "same stage (about 2x from clock and IPC, 2x from 128-bit NEON vs AVX2/AVX-512 in "
                 "OpenCV and NumPy kernels); an assumption, not a measurement",
        paper_ms=61.9),
}
PAPER = {"gflops": 124.7, "params_m": 273.0, "ms": {"rtx2080ti": 38.2, "jetson-tx2": 61.9}}


@dataclass(frozen=True)
class Efficiency:
    """Fraction of the compute peak a real engine reaches, and where that figure comes from."""

    compute: float = 0.20
    source: str = ("FastDepth on Jetson TX2: 0.74 GFLOPs in 5.6 ms = 132 GFLOP/s = 20% of the 0.67 "
                   "TFLOP/s FP32 peak (ANCHORS.md); applied to both targets and precisions")


def peak_tflops(target: Target, precision: str) -> float:
    """The target's compute peak in TFLOP/s at precision ("fp32" or "fp16")."""
    return target.fp16_tflops if precision == "fp16" else target.fp32_tflops


def roofline_ms(flops: float, nbytes: float, peak_flops: float, efficiency: float,
                bandwidth: float) -> tuple[float, float, float]:
    """Roofline time in ms: (max, compute ms = flops / (peak x eff), memory ms = bytes / bandwidth); peak FLOP/s, bandwidth B/s."""
    compute = 1e3 * flops / (peak_flops * efficiency)
    memory = 1e3 * nbytes / bandwidth
    return max(compute, memory), compute, memory


def project_graph(cost: GraphCost, target: Target, precision: str, eff: Efficiency) -> dict:
    """Projected ms of one graph call on target at precision, with the inputs used."""
    nbytes = cost.bytes_at(2 if precision == "fp16" else 4)
    peak = peak_tflops(target, precision)
    ms, c_ms, m_ms = roofline_ms(cost.flops, nbytes, peak * 1e12, eff.compute, target.bandwidth_gbs * 1e9)
    return {"ms": ms, "compute_ms": c_ms, "memory_ms": m_ms,
            "bound": "compute" if c_ms >= m_ms else "memory",
            "inputs": {"gflops": cost.flops / 1e9, "mbytes": nbytes / 1e6, "peak_tflops": peak,
                       "efficiency": eff.compute, "bandwidth_gbs": target.bandwidth_gbs}}


def project_end_to_end(costs: dict[str, GraphCost], iterations: int, cpu_stage_ms: dict[str, float],
                       target: Target, precision: str, eff: Efficiency, mask_on_nets: bool = True) -> dict:
    """Projected ms per frame: nets (static + dynamic + T x iebins_step) + non-net stages x CPU slowdown."""
    calls = {"static_net": 1, "dynamic_net": 1, "iebins_step": iterations}
    per_graph = {n: project_graph(costs[n], target, precision, eff) for n in NET_GRAPHS if n in costs}
    net_ms = sum(per_graph[n]["ms"] * calls[n] for n in per_graph)
    if target.cpu_slowdown is None:
        cpu = {"ms": None, "note": "not projected"}
        total = interval = None
        threads: dict[str, float] | None = None
    else:
        scaled = {k: v * target.cpu_slowdown for k, v in cpu_stage_ms.items()}
        cpu = {"ms": sum(scaled.values()), "per_stage_ms": scaled,
               "measured_here_ms": dict(cpu_stage_ms), "slowdown": target.cpu_slowdown}
        total = net_ms + cpu["ms"]
        interval, threads = pipelined_ms(net_ms, scaled, mask_on_nets)
    return {
        "ms": total, "net_ms": net_ms, "fps": (1e3 / total) if total else None,
        "pipelined": {"ms": interval, "fps": (1e3 / interval) if interval else None, "threads_ms": threads,
                      "note": "frame interval of dimde-infer's 5 threads (needs >= 5 CPU cores on the target)"},
        "projection": True,
        "per_graph": per_graph, "cpu_stages": cpu,
        "inputs": {"target": target.label, "precision": precision,
                   "peak_tflops": peak_tflops(target, precision), "bandwidth_gbs": target.bandwidth_gbs,
                   "efficiency": eff.compute, "efficiency_source": eff.source,
                   "calls_per_frame": {n: calls[n] for n in per_graph},
                   "dynamic_net": "assumed to run on every frame (worst case)",
                   "cpu_note": target.cpu_note,
                   "not_modelled": "kernel launches, host-device copies, engine build"},
        "paper": {"ms": target.paper_ms, "gflops": PAPER["gflops"],
                  "paper_model_ms_at_this_efficiency":
                      1e3 * PAPER["gflops"] * 1e9 / (peak_tflops(target, precision) * 1e12 * eff.compute)},
    }


def project_all(costs: dict[str, GraphCost], iterations: int, cpu_stage_ms: dict[str, float],
                targets: list[str], eff: Efficiency, mask_on_nets: bool = True) -> dict:
    """projections.<target>.<precision> for every named target and both precisions."""
    return {t: {p: project_end_to_end(costs, iterations, cpu_stage_ms, TARGETS[t], p, eff, mask_on_nets)
                for p in PRECISIONS} for t in targets}


def measure_cpu_peak(sizes: tuple[int, ...] = (256, 512, 1024), repeats: int = 20) -> float:
    """This CPU's float32 matmul rate in GFLOP/s: best over sizes n and `repeats` NumPy n x n matmuls (2 n^3 FLOPs).

    Best-of, because other work on the machine only ever slows a run down; on a busy machine it is
    still a lower bound of the peak (so efficiencies derived from it are upper bounds).
    """
    rng = np.random.default_rng(0)
    best_rate = 0.0
    for n in sizes:
        a = rng.standard_normal((n, n), dtype=np.float32)
        b = rng.standard_normal((n, n), dtype=np.float32)
        a @ b  # warm-up
        for _ in range(repeats):
            t0 = time.perf_counter()
            a @ b
            best_rate = max(best_rate, 2.0 * n ** 3 / (time.perf_counter() - t0) / 1e9)
    return best_rate


def measure_bandwidth(mbytes: int = 64, repeats: int = 5) -> float:
    """This machine's memory bandwidth in GB/s from the best of `repeats` copies of an mbytes array (read + write)."""
    src = np.ones(mbytes * 1_000_000 // 4, dtype=np.float32)
    dst = np.empty_like(src)
    np.copyto(dst, src)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.copyto(dst, src)
        best = min(best, time.perf_counter() - t0)
    return 2.0 * src.nbytes / best / 1e9


def calibrate_cpu(costs: dict[str, GraphCost], measured_ms: dict[str, float], peak_gflops: float,
                  bandwidth_gbs: float) -> dict:
    """Per graph on this CPU: efficiency = FLOPs / (matmul peak x measured time) (as the FastDepth 20 %), + roofline ms."""
    out = {}
    for name, ms in measured_ms.items():
        if name not in costs or not ms:
            continue
        compute_ms = 1e3 * costs[name].flops / (peak_gflops * 1e9)
        roof, _, _ = roofline_ms(costs[name].flops, costs[name].bytes, peak_gflops * 1e9, 1.0, bandwidth_gbs * 1e9)
        out[name] = {"measured_ms": ms, "compute_ms_at_peak": compute_ms, "roofline_ms": roof,
                     "efficiency": compute_ms / ms}
    return {"cpu_peak_gflops": peak_gflops, "cpu_bandwidth_gbs": bandwidth_gbs,
            "peak_source": "best float32 NumPy matmul (256^3 .. 1024^3, 20 tries each) on this machine; "
                           "a lower bound of the peak when other work shares the CPU",
            "note": "efficiency = FLOPs / (peak x measured ms); the byte term assumes every activation goes "
                    "through DRAM, which large CPU caches avoid, so roofline_ms can exceed the measured time",
            "graphs": out}


def target_table() -> list[dict]:
    """The targets as plain dicts (for JSON / docs)."""
    return [asdict(t) for t in TARGETS.values()]
