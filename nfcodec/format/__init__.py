"""The .nfv stream format: records, checksums and the index (SPEC.md).

This layer speaks bytes, msgpack and numpy only; it knows nothing of torch.
"""

from .architecture import Architecture, FieldArchitecture, LatentArchitecture, parameter_count
from .framing import MAGIC, as_stored, stored_with_size
from .legacy import DTYPES, Coding
from .reader import DAMAGED, StreamReader
from .records import (
    MAX_BFRAME_DISTANCE,
    BFrame,
    Header,
    IFrame,
    IndexEntry,
    PFrame,
    StepCodes,
    modelled_grids,
    pframe_contexts,
    predicted_grids,
    residual_shape,
)
from .sources import hold_writer_lock, partial_path, writer_active
from .versions import READABLE_VERSIONS, VERSION, WRITTEN_VERSIONS, Features, features, written_version
from .writer import StreamWriter

__all__ = [
    "MAX_BFRAME_DISTANCE",
    "BFrame",
    "DAMAGED",
    "DTYPES",
    "MAGIC",
    "READABLE_VERSIONS",
    "VERSION",
    "WRITTEN_VERSIONS",
    "Features",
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
    "stored_with_size",
    "features",
    "written_version",
    "parameter_count",
    "pframe_contexts",
    "modelled_grids",
    "predicted_grids",
    "residual_shape",
    "hold_writer_lock",
    "partial_path",
    "writer_active",
]
