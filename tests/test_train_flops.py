"""Training FLOPs (`dimde-bench --train`'s peak share): a convolution's backward costs two forward-sized
convolutions, grouped (depthwise) ones included."""
from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

from dimde_models.train_bench import flop_counter  # noqa: E402

pytestmark = pytest.mark.torch


def _flops(counter: FlopCounterMode, conv: torch.nn.Module, x: torch.Tensor) -> tuple[int, int]:
    """(forward, backward) FLOPs of conv on x, counted by counter."""
    with counter:
        conv(x).square().sum().backward()
    ops = {str(k): v for k, v in counter.get_flop_counts()["Global"].items()}
    return ops["aten.convolution"], ops.get("aten.convolution_backward", 0)


@pytest.mark.parametrize("make, grad_input", [
    (lambda: torch.nn.Conv2d(8, 16, 3, padding=1), True),
    (lambda: torch.nn.Conv2d(8, 16, 3, stride=2, padding=1), True),
    (lambda: torch.nn.Conv2d(8, 16, 3, padding=1), False),                 # a first layer: no input gradient
    (lambda: torch.nn.ConvTranspose2d(16, 8, 4, stride=2, padding=1), True),
])
def test_a_dense_convolution_is_counted_as_torch_counts_it(make, grad_input: bool) -> None:
    conv = make()
    x = torch.randn(2, conv.in_channels, 12, 20, requires_grad=grad_input)
    ours, stock = _flops(flop_counter(), conv, x), _flops(FlopCounterMode(display=False), conv, x)
    assert ours == stock
    assert ours[1] == (2 if grad_input else 1) * ours[0]


def test_a_depthwise_convolution_backward_costs_twice_its_forward() -> None:
    conv = torch.nn.Conv2d(32, 32, 3, padding=1, groups=32, bias=False)
    x = torch.randn(2, 32, 12, 20, requires_grad=True)
    forward, backward = _flops(flop_counter(), conv, x)
    assert forward == 2 * 2 * 32 * 12 * 20 * 9                             # 2 FLOPs a MAC, one input channel
    assert backward == 2 * forward
    # torch's own formula: the input gradient plus a weight gradient counted as dense (32 input channels)
    assert _flops(FlopCounterMode(display=False), conv, x)[1] == 33 * forward
