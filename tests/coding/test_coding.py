"""The coding layer: contexts, steps and the rules the coder and the encoder's rate share."""

from __future__ import annotations

import numpy as np
import torch

from nfcodec.coding import contexts
from nfcodec.coding.contexts import CONTEXT_SHIFTS, NEAR, neighbour_contexts


def test_the_context_rule_answers_numpy_and_torch_alike():
    """One rule for the coder (numpy) and the encoder's rate term (torch): the same contexts."""
    q = np.random.default_rng(2).integers(-4, 5, (9, 13))
    q[3:6, 2:9] = 0
    numpy_contexts = contexts(q)
    torch_contexts = contexts(torch.from_numpy(q))
    assert isinstance(torch_contexts, torch.Tensor) and torch_contexts.dtype == torch.int64
    np.testing.assert_array_equal(torch_contexts.numpy(), numpy_contexts)
    left = np.pad(np.minimum(np.abs(q), 2), ((0, 0), (1, 0)))[:, :-1]
    up = np.pad(np.minimum(np.abs(q), 2), ((1, 0), (0, 0)))[:-1, :]
    np.testing.assert_array_equal(numpy_contexts, np.minimum(3, left + up))


def test_the_decode_loop_reads_its_table_off_the_rule():
    table = neighbour_contexts()
    assert len(table) == NEAR + 1 and all(len(row) == NEAR + 1 for row in table)
    assert table == [[min(len(CONTEXT_SHIFTS) - 1, left + up) for up in range(NEAR + 1)] for left in range(NEAR + 1)]


def test_the_format_and_coding_layers_load_without_torch_or_pyav():
    """Under any package face (the coordinator's lazy one, or none), ``nfcodec.format`` and
    ``nfcodec.coding`` load numpy, msgpack and constriction only: here with the face left out."""
    import subprocess
    import sys
    from pathlib import Path

    package = Path(__file__).resolve().parents[2] / "nfcodec"
    code = (
        "import sys, types\n"
        f"face = types.ModuleType('nfcodec'); face.__path__ = [{str(package)!r}]\n"
        "sys.modules['nfcodec'] = face\n"
        "import nfcodec.format, nfcodec.coding\n"
        "print(sorted(m for m in ('torch', 'av', 'PIL', 'cv2') if m in sys.modules))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"
