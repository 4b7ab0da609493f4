"""Roofline projection arithmetic on worked cases."""
from __future__ import annotations

import pytest

from dimde_measure.flops import GraphCost
from dimde_measure.projection import (TARGETS, Efficiency, calibrate_cpu, measure_bandwidth, measure_cpu_peak,
                                    project_all, project_end_to_end, project_graph, roofline_ms)


def _cost(name: str, gflops: float, mbytes: float) -> GraphCost:
    """A graph whose bytes are all FP32 tensors."""
    nbytes = int(mbytes * 1e6)
    return GraphCost(name=name, flops=gflops * 1e9, macs=gflops * 5e8, weight_bytes=0, activation_bytes=nbytes,
                     float_bytes=nbytes, float_elems=nbytes // 4, params=0)


def test_roofline_compute_and_memory_bound() -> None:
    # 2.68 GFLOPs on 13.4 TFLOP/s at 20 %: 2.68e9 / 2.68e12 s = 1.0 ms; 61.6 MB / 616 GB/s = 0.1 ms
    ms, c, m = roofline_ms(2.68e9, 61.6e6, 13.4e12, 0.2, 616e9)
    assert (ms, c, m) == pytest.approx((1.0, 1.0, 0.1))
    ms, c, m = roofline_ms(1e6, 616e6, 13.4e12, 0.2, 616e9)
    assert ms == pytest.approx(1.0) and m == ms and c < m


def test_graph_projection_fp16_halves_bytes_and_doubles_peak() -> None:
    tx2 = TARGETS["jetson-tx2"]
    cost = _cost("static_net", gflops=1.34, mbytes=119.4)
    p32 = project_graph(cost, tx2, "fp32", Efficiency(compute=0.2))
    # 1.34e9 / (0.67e12 * 0.2) = 10 ms; 119.4e6 / 59.7e9 = 2 ms
    assert p32["ms"] == pytest.approx(10.0) and p32["memory_ms"] == pytest.approx(2.0)
    assert p32["bound"] == "compute"
    p16 = project_graph(cost, tx2, "fp16", Efficiency(compute=0.2))
    assert p16["compute_ms"] == pytest.approx(1.34e9 / (1.33e12 * 0.2) * 1e3)
    assert p16["memory_ms"] == pytest.approx(1.0)
    assert p16["inputs"]["mbytes"] == pytest.approx(119.4 / 2)


def test_end_to_end_counts_iterations_and_cpu_slowdown() -> None:
    costs = {"static_net": _cost("static_net", 1.34, 0.0), "dynamic_net": _cost("dynamic_net", 0.67, 0.0),
             "iebins_step": _cost("iebins_step", 0.134, 0.0)}
    eff = Efficiency(compute=0.2)
    res = project_end_to_end(costs, 5, {"flow": 2.0, "dsa": 0.5, "upsample": 1.5}, TARGETS["jetson-tx2"], "fp32", eff)
    # nets: 10 + 5 + 5 x 1 = 20 ms; CPU stages 4 ms x 4 = 16 ms
    assert res["net_ms"] == pytest.approx(20.0)
    assert res["cpu_stages"]["ms"] == pytest.approx(16.0)
    assert res["ms"] == pytest.approx(36.0)
    assert res["projection"] is True
    # pipelined: flow (prepare thread) 8 ms, nets thread 20 + dsa 2 = 22 ms, the source-size finish 6 ms
    # on its own thread -> the interval is 22 ms
    pl = res["pipelined"]
    assert pl["threads_ms"] == pytest.approx({"decode": 0.0, "prepare": 8.0, "nets": 22.0, "finish": 6.0,
                                              "write": 0.0})
    assert pl["ms"] == pytest.approx(22.0) and pl["fps"] == pytest.approx(1e3 / 22.0)
    # masks that need the static depth (the default's road bound and gate, --motion-depth) run beside the
    # nets; without the road bound, in the prepare thread
    masks = {"flow": 2.0, "mask": 1.0}
    beside = project_end_to_end(costs, 5, masks, TARGETS["jetson-tx2"], "fp32", eff)["pipelined"]["threads_ms"]
    ahead = project_end_to_end(costs, 5, masks, TARGETS["jetson-tx2"], "fp32", eff,
                               mask_on_nets=False)["pipelined"]["threads_ms"]
    assert (beside["prepare"], beside["nets"]) == pytest.approx((8.0, 24.0))
    assert (ahead["prepare"], ahead["nets"]) == pytest.approx((12.0, 20.0))
    slow = project_end_to_end(costs, 5, {"flow": 9.0, "write": 1.0}, TARGETS["jetson-tx2"], "fp32", eff)
    assert slow["pipelined"]["ms"] == pytest.approx(36.0) and slow["ms"] == pytest.approx(60.0)
    assert res["inputs"]["calls_per_frame"]["iebins_step"] == 5
    assert res["paper"]["ms"] == 61.9
    assert res["paper"]["paper_model_ms_at_this_efficiency"] == pytest.approx(124.7e9 / (0.67e12 * 0.2) * 1e3)
    allp = project_all(costs, 0, {}, ["rtx2080ti", "jetson-tx2"], eff)
    assert set(allp) == {"rtx2080ti", "jetson-tx2"} and set(allp["rtx2080ti"]) == {"fp32", "fp16"}
    # T = 0 leaves static + dynamic only: (1.34 + 0.67) GFLOPs / 2.68 TFLOP/s = 0.75 ms
    assert allp["rtx2080ti"]["fp32"]["net_ms"] == pytest.approx(0.75)


def test_cpu_calibration_is_measured() -> None:
    peak = measure_cpu_peak(sizes=(256,), repeats=2)
    bw = measure_bandwidth(mbytes=8, repeats=2)
    assert 0.01 < peak < 1e5 and bw > 0.001  # GFLOP/s, GB/s: measured, so only sanity bounds (CI may be loaded)
    cal = calibrate_cpu({"static_net": _cost("static_net", 2.0 * peak / 1e3, 0.0)}, {"static_net": 4.0}, peak, bw)
    # 2 ms at peak (2 * peak MFLOP at peak GFLOP/s) against a measured 4 ms: 50 %
    assert cal["graphs"]["static_net"]["compute_ms_at_peak"] == pytest.approx(2.0)
    assert cal["graphs"]["static_net"]["efficiency"] == pytest.approx(0.5)
