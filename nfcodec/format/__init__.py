"""The .nfv stream format: records, checksums and the index (SPEC.md).

This layer speaks bytes, msgpack and numpy only; it knows nothing of torch.
"""

from .container import DAMAGED, MAGIC, READABLE_VERSIONS, VERSION, StreamReader, StreamWriter, as_stored
from .records import (
    Architecture,
    Coding,
    FieldArchitecture,
    Header,
    IFrame,
    IndexEntry,
    LatentArchitecture,
    PFrame,
    StepCodes,
    parameter_count,
    pframe_contexts,
    predicted_grids,
)
from .sources import hold_writer_lock, partial_path, writer_active
from .tensors import DTYPES

__all__ = [
    "DAMAGED",
    "DTYPES",
    "MAGIC",
    "READABLE_VERSIONS",
    "VERSION",
    "Architecture",
    "Coding",
    "FieldArchitecture",
    "Header",
    "IFrame",
    "IndexEntry",
    "LatentArchitecture",
    "PFrame",
    "StepCodes",
    "StreamReader",
    "StreamWriter",
    "as_stored",
    "parameter_count",
    "pframe_contexts",
    "predicted_grids",
    "hold_writer_lock",
    "partial_path",
    "writer_active",
]
