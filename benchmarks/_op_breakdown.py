"""Where one call's work goes, by op: its matmul FLOPs (``FlopCounterMode``), its CPU time under
``torch.profiler`` bucketed into matmuls, memory traffic, reductions, elementwise ops and the rest, and its
matmuls recorded (ops, shapes, strides) to be replayed alone."""

from __future__ import annotations

from collections import defaultdict

import torch
from torch.utils.flop_counter import FlopCounterMode


class _GlobalOnly:
    """Stands in for FlopCounterMode's module tracker: counts everything under "Global".

    The tracker's tensor hooks refuse ``autograd.grad`` on a leaf input (the
    naive reference does exactly that), and per-module counts are not needed.
    """

    parents = {"Global"}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def count_flops(fn) -> tuple[float, dict]:
    counter = FlopCounterMode(display=False)
    counter.mod_tracker = _GlobalOnly()
    with counter:
        fn()
    by_op = {str(k): v for k, v in counter.get_flop_counts().get("Global", {}).items()}
    return float(counter.get_total_flops()), by_op


_MATMUL = {
    "aten::bmm",
    "aten::mm",
    "aten::addmm",
    "aten::baddbmm",
    "aten::addbmm",
    "aten::matmul",
    "aten::linear",
    "aten::dot",
}
_MEMORY = {
    "aten::copy_",
    "aten::clone",
    "aten::contiguous",
    "aten::fill_",
    "aten::zero_",
    "aten::zeros",
    "aten::zeros_like",
    "aten::constant_pad_nd",
    "aten::cat",
    "aten::stack",
    "aten::index",
    "aten::index_select",
    "aten::empty",
    "aten::empty_like",
    "aten::empty_strided",
    "aten::new_zeros",
    "aten::_to_copy",
    "aten::expand",
    "aten::reshape",
    "aten::view",
    "aten::as_strided",
    "aten::narrow",
    "aten::slice",
    "aten::select",
    "aten::transpose",
    "aten::permute",
    "aten::squeeze",
    "aten::unsqueeze",
    "aten::t",
    "aten::detach",
    "aten::_unsafe_view",
    "aten::unbind",
    "aten::ones_like",
}
_REDUCTION = {
    "aten::sum",
    "aten::mean",
    "aten::std",
    "aten::var",
    "aten::std_mean",
    "aten::var_mean",
    "aten::max",
    "aten::any",
}


def profile_breakdown(step, label: str, top: int = 14) -> None:
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        step()
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    buckets = defaultdict(float)
    for e in events:
        name = e.key
        if name in _MATMUL:
            bucket = "matmul (bmm/mm/addmm)"
        elif name in _MEMORY:
            bucket = "memory (copy/fill/pad/cat/views)"
        elif name in _REDUCTION:
            bucket = "reductions (sum/mean/std)"
        elif name.startswith("aten::"):
            bucket = "elementwise (activations, their backward, mul/add/abs/sgn, BCE, randn...)"
        else:
            bucket = "autograd / Python frames"
        buckets[bucket] += e.self_cpu_time_total
    print(f"\n[profile] {label}: one batch under torch.profiler, self CPU time {total / 1e6:.2f} s")
    for bucket, t in sorted(buckets.items(), key=lambda kv: -kv[1]):
        print(f"  {100 * t / total:5.1f}%  {bucket}")
    if top:
        print("  top ops by self time:")
    for e in sorted(events, key=lambda e: -e.self_cpu_time_total)[:top]:
        print(f"    {100 * e.self_cpu_time_total / total:5.1f}%  {e.key:<34} calls {e.count:4d}")


MATMULS = ("mm", "addmm", "bmm", "baddbmm")


def record_matmuls(fn) -> list:
    """``(op, args' shapes and strides)`` of every matmul ``fn()`` runs, in order (forward and backward)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    calls = []

    class Recorder(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            name = func.overloadpacket.__name__
            if name in MATMULS:
                calls.append((name, [(a.shape, a.stride()) for a in args if isinstance(a, torch.Tensor)]))
            return func(*args, **(kwargs or {}))

    with Recorder():
        fn()
    return calls


def replay_matmuls(calls: list):
    """A function running the recorded matmuls alone (same ops, shapes and strides, random data), in order."""
    ops = []
    for name, specs in calls:
        # the recorded strides (transposed weights, the Q nets' broadcast input) over random storage
        tensors = [
            torch.randn(1 + sum((n - 1) * st for n, st in zip(shape, stride))).as_strided(shape, stride)
            for shape, stride in specs
        ]
        ops.append((getattr(torch, name), tensors))

    def run():
        for op, tensors in ops:
            op(*tensors)

    return run
