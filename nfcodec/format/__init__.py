"""The .nfv stream format: records, checksums and the index (SPEC.md).

This layer speaks bytes, msgpack and numpy only; it knows nothing of torch.
"""

from .container import DAMAGED, MAGIC, VERSION, StreamReader, StreamWriter
from .sources import hold_writer_lock, writer_active
from .records import Architecture, Header, IFrame, IndexEntry, PFrame
from .tensors import DTYPES

__all__ = [
    "DAMAGED",
    "DTYPES",
    "MAGIC",
    "VERSION",
    "Architecture",
    "Header",
    "IFrame",
    "IndexEntry",
    "PFrame",
    "StreamReader",
    "StreamWriter",
    "hold_writer_lock",
    "writer_active",
]
