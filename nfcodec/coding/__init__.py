"""The coding of numbers: quantisation steps, priors and their frequency tables, the rANS
coder, contexts and grid prediction (SPEC.md, section 2).

numpy and constriction only: no torch, no msgpack, no format versions. ``nfcodec.format``
frames and parses records and calls this layer for their coded bytes.
"""

from .contexts import CONTEXT_SHIFTS, contexts
from .steps import STEP_CODES, step_code, step_size

__all__ = ["CONTEXT_SHIFTS", "STEP_CODES", "contexts", "step_code", "step_size"]
