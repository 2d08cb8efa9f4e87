"""MKL's vector maths resolved before torch computes anything in parallel.

ATen sends float unary ops of contiguous tensors (exp, log, sqrt, ...) to MKL VML, each
intra-op thread on its own chunk. The oneMKL of torch's CPU wheels (2024.2) chooses each VML
function's kernel on that function's first call in a process; when several threads make that
first call at once, one of them can run a low-accuracy kernel for its chunk of that one call
(pytorch/pytorch#188792). Measured here: in 1 of 101 fresh 60-step training processes the
first render's scales (``exp`` of 1,481 x 3 log-scales, two threads) came out wrong in the
second thread's half, by up to 3.6e-4 in the conics, and that run parted from its twin. One
call of each function on one thread, before any parallel use, settles the choice.

:func:`warm_up` does that; ``import sharpsplat`` arranges for it to run as soon as torch is
imported (or at once if torch already is), so every entry point gets it without asking.
"""

from __future__ import annotations

# The float ops whose results depend on MKL's instruction set on torch 2.13 (so they run through
# VML: tests/test_vml_warmup.py finds them afresh), plus abs and float32 sin / cos, whose bits did
# not change with it here (VML may compute them all the same); an op outside VML costs the call.
VML_OPS = ("abs", "acos", "asin", "atan", "cos", "erf", "erfc", "erfinv", "exp", "log", "log10",
           "log2", "sin", "sqrt", "tan", "tanh")  # fmt: skip

_warmed = False


def warm_up() -> None:
    """Call every VML op once on one element (below ATen's grain: this thread only), for
    float32 and float64. Idempotent; 3-50 ms the first time (measured under load, the larger
    where MKL initialises in it)."""
    global _warmed
    if _warmed:
        return
    import torch

    for dtype in (torch.float32, torch.float64):
        x = torch.full((1,), 0.5, dtype=dtype)
        for op in VML_OPS:
            getattr(torch, op)(x)
    _warmed = True


def warmed() -> bool:
    """Whether :func:`warm_up` has run in this process."""
    return _warmed
