"""Counting a model's FLOPs with torch's FlopCounterMode, the CPU's attention kernels included.

    with flop_counter() as fc:
        model(batch)["loss"].backward()
    fc.get_total_flops()

torch's counter has formulas for the GPU attention kernels but not for the CPU's flash attention
(`_scaled_dot_product_flash_attention_for_cpu` and its backward), which is what
F.scaled_dot_product_attention runs on the CPU; left alone it counts no attention at all there.
The CPU kernels get the GPU kernels' formulas (two matmuls forward; the backward's count).
"""

from __future__ import annotations

import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_backward_flop_count, sdpa_flop_count

aten = torch.ops.aten


def _cpu_attention(query, key, value, *args, out_shape=None, **kwargs) -> int:
    return sdpa_flop_count(query, key, value)


def _cpu_attention_backward(grad_out, query, key, value, *args, out_shape=None, **kwargs) -> int:
    return sdpa_backward_flop_count(grad_out, query, key, value)


CPU_ATTENTION = {
    aten._scaled_dot_product_flash_attention_for_cpu: _cpu_attention,
    aten._scaled_dot_product_flash_attention_for_cpu_backward: _cpu_attention_backward,
}


def flop_counter(**kwargs) -> FlopCounterMode:
    """A FlopCounterMode (display off unless asked) that also counts the CPU's attention."""
    kwargs.setdefault("display", False)
    return FlopCounterMode(custom_mapping=CPU_ATTENTION, **kwargs)
