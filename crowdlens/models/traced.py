"""A TorchScript trace of a network for inputs without padding: the fast path of single-state decisions.

A robot decides for one state at a time. At that size the networks' arithmetic is small and
Python's per-module overhead (about 40 module calls and small ops per decision) dominates the
latency. ``trace_unpadded`` records a module's forward once as frozen TorchScript: the same aten
ops in the same order without the interpreter between them, bit-identical to the eager forward
(tests/test_eval_controllers.py) and about 2.5× faster at batch 1.

The trace holds for ego rows without padding humans, of any batch and crowd size: the SARL
encoder's padding branch and the shape checks are recorded as constants, so callers use the
trace only when every human is real (a single observed state always is) and the eager module
otherwise.
"""

from __future__ import annotations

import warnings

import torch
from torch import nn
from torch.jit._trace import TracerWarning

from crowdlens.sim.observe import EGO_DIM


def trace_unpadded(module: nn.Module) -> torch.jit.ScriptModule:
    """A frozen trace of ``module(ego, mask)`` (put in eval mode) for masks with no padding.

    The example input is one state of two humans; a trace records sizes as operations, so it
    serves any batch and crowd size. Freezing copies the weights into the trace: build it from
    the final weights, and again if they change.
    """
    example = (torch.zeros(1, 2, EGO_DIM), torch.ones(1, 2, dtype=torch.bool))
    with warnings.catch_warnings():
        # The shape checks and the padding test become constants of the trace: that is intended.
        warnings.simplefilter("ignore", TracerWarning)
        # torch 2.13 marks TorchScript deprecated in favour of torch.compile / torch.export, which
        # compile through dynamo for seconds per controller; this trace takes ~50 ms.
        warnings.simplefilter("ignore", DeprecationWarning)
        traced = torch.jit.trace(module.eval(), example, check_trace=False)
        frozen: torch.jit.ScriptModule = torch.jit.freeze(traced)
    return frozen
