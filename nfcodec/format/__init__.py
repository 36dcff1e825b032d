"""The .nfv stream format: records, checksums and the index (SPEC.md).

This layer speaks bytes, msgpack and numpy only; it knows nothing of torch.
"""

from .container import MAGIC, VERSION, StreamReader, StreamWriter
from .records import Architecture, Header, IFrame, IndexEntry, PFrame
from .tensors import DTYPES

__all__ = [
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
]
