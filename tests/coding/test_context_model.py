"""An I-frame's context model (SPEC.md 2.5, "Modelled grids"): its integer arithmetic, its coding
order, its fit, and the record that keeps the shorter of the two forms."""

from __future__ import annotations

import io

import numpy as np
import pytest

from nfcodec.coding.context_model import LAYER_SHAPES, MODEL_BYTES, NEIGHBOURS, ContextModel, Fronts, modelled_residuals
from nfcodec.coding.priors import code_tensors, decode_tensors
from nfcodec.coding.steps import quantised, step_code
from nfcodec.errors import CorruptRecordError
from nfcodec.format import VERSION, Header, IFrame, LatentArchitecture, StepCodes, StreamReader, StreamWriter

STEP = step_code(2**-6)


def random_model(seed: int) -> ContextModel:
    """A model of random int8 weights and int16 biases, as a record may hold any."""
    rng = np.random.default_rng(seed)
    return ContextModel(tuple(rng.integers(-128, 128, shape) for shape in LAYER_SHAPES),
                        tuple(rng.integers(-3000, 3000, rows) for rows, _ in LAYER_SHAPES))


def spec_outputs(model: ContextModel, x: list[int]) -> tuple[int, int]:
    """SPEC.md's network on one element's neighbours, in Python integers: (prediction, table)."""
    a = [256 * max(-255, min(255, v)) for v in x]
    for k, (w, b) in enumerate(zip(model.weights, model.biases)):
        a = [(sum(int(w[o, n]) * a[n] for n in range(len(a))) + 32 * int(b[o])) // 32 for o in range(len(b))]
        a = [max(0, v) for v in a] if k < 2 else a
    h = max(-(1 << 16), min(1 << 16, (a[0] + 64) // 128))
    code = max(0, min(31, (a[1] + 128) // 256))
    return h // 2, 2 * code + h % 2


def test_the_integer_network_is_the_spec_s_arithmetic():
    rng = np.random.default_rng(1)
    for seed in range(4):
        model = random_model(seed)
        neighbours = rng.integers(-400, 400, (300, len(NEIGHBOURS)))
        prediction, table = model.outputs(neighbours)
        assert [spec_outputs(model, row.tolist()) for row in neighbours] == list(zip(prediction.tolist(), table.tolist()))
        assert model == ContextModel.from_bytes(model.to_bytes(), "test") and len(model.to_bytes()) == MODEL_BYTES


def test_fronts_visit_every_element_once_after_every_neighbour_it_reads():
    for shape in [(1, 1), (1, 7), (6, 1), (5, 9), (12, 3)]:
        plan = Fronts(shape)
        fronts = list(plan)
        assert all(place.size for place, _, _ in fronts)
        assert np.array_equal(np.concatenate([p for p, _, _ in fronts]), plan.all()[0])
        assert sorted(plan.all()[0].tolist()) == list(range(shape[0] * shape[1]))
        seen = set()
        for place, _, _ in fronts:
            for p in place.tolist():
                i, j = divmod(p, shape[1])
                for di, dj in NEIGHBOURS:
                    y, x = i + di, j + dj
                    assert not (0 <= y < shape[0] and 0 <= x < shape[1]) or y * shape[1] + x in seen
            seen.update(place.tolist())


def checkerboard(shape: tuple[int, int], seed: int) -> np.ndarray:
    """Integers that the fixed prediction misses by 2.5 x 40 and a model predicting -left by the noise."""
    rng = np.random.default_rng(seed)
    return 40 * (-1) ** np.add.outer(np.arange(shape[0]), np.arange(shape[1])) + rng.integers(-3, 4, shape)


def test_modelled_grids_decode_to_their_integers_under_any_model():
    """Any model, even a poor one, codes grids that decode exactly (the peak covers its residuals)."""
    grids = [checkerboard((9, 13), 0) * 2.0**-6, checkerboard((5, 7), 1) * 2.0**-6, np.zeros((3, 4)),
             checkerboard((6, 1), 2) * 2.0**-6, checkerboard((1, 5), 3) * 2.0**-6]
    layers = [np.random.default_rng(2).normal(0, 0.3, (4, 4))]
    arrays = [a.astype(np.float32) for a in grids + layers]
    steps = [STEP] * len(arrays)
    for model in (random_model(5), random_model(6)):
        priors, code = code_tensors(arrays, steps, "test", predicted=len(grids), model=model)
        back, _ = decode_tensors(priors, code, [a.shape for a in arrays], tuple(steps), "test", predicted=len(grids),
                                 model=model)
        for got, want in zip(back, quantised(arrays, steps)):
            np.testing.assert_array_equal(np.rint(got / 2.0**-6), want)


def test_the_fit_learns_what_the_fixed_prediction_misses():
    """A grid whose neighbours alternate in sign: the fitted model codes it in well under the fixed
    prediction's bytes, its 164 bytes counted."""
    from nfcodec.encoder.context_fit import fit_context_model

    q = checkerboard((48, 64), 3)
    model = fit_context_model([q], seed=0)
    arrays, steps = [(q * 2.0**-6).astype(np.float32)], [STEP]
    fixed = sum(map(len, code_tensors(arrays, steps, "test", predicted=1)))
    modelled = sum(map(len, code_tensors(arrays, steps, "test", predicted=1, model=model))) + MODEL_BYTES
    assert modelled < 0.8 * fixed, (modelled, fixed)
    residuals, _ = modelled_residuals(model, q)
    assert np.abs(residuals).mean() < 0.25 * np.abs(q).mean()


ARCH = LatentArchitecture(levels=2, hidden_width=4, hidden_layers=1, motion_block=4)


def header(width: int, height: int) -> Header:
    count = len(ARCH.matrix_shapes(width, height))
    return Header(width=width, height=height, fps=(25, 1), mode="sequential", rank=2, architecture=ARCH,
                  encoder="test", steps=StepCodes((STEP,) * count, (step_code(2**-3),) + (STEP,) * (2 * count) + (STEP,)))


def iframe(width: int, height: int, model: ContextModel | None) -> IFrame:
    rng = np.random.default_rng(4)
    grids = [(checkerboard(shape, k) * 2.0**-6).astype(np.float32) for k, shape in enumerate(ARCH.grid_shapes(width, height))]
    layers = [rng.normal(0, 0.3, shape).astype(np.float32) for shape in ARCH.layer_shapes()]
    return IFrame(0, grids + layers, context_model=model)


def test_an_iframe_keeps_the_shorter_of_its_two_forms():
    """With a model that pays, the record has 5 elements and reads back with it; with one that does
    not (or none), 4, as version 10 wrote them; either way the same matrices."""
    from tests.format.golden.make_golden import checkerboard_model

    head = header(48, 32)
    for model, elements in ((checkerboard_model(), 5), (random_model(7), 4), (None, 4)):
        record = iframe(48, 32, model)
        body = record.to_body(head)
        assert len(body) == elements
        back = IFrame.from_body(body, head, "frame 0", 11)
        assert (back.context_model is not None) == (elements == 5)
        for got, want in zip(back.matrices, record.matrices):
            np.testing.assert_array_equal(got, np.rint(want / 2.0**-6).astype(np.float32) * np.float32(2.0**-6))


def test_a_model_where_its_version_has_none_or_of_the_wrong_size_is_a_damaged_record():
    from tests.format.golden.make_golden import checkerboard_model

    head = header(48, 32)
    body = iframe(48, 32, checkerboard_model()).to_body(head)
    with pytest.raises(CorruptRecordError, match="frame 0"):
        IFrame.from_body(body, head, "frame 0", 10)
    with pytest.raises(CorruptRecordError, match="context model of 164 bytes"):
        IFrame.from_body(body[:4] + [body[4][:-1]], head, "frame 0", 11)
    hostile = body[:4] + [ContextModel(checkerboard_model().weights, (np.zeros(8, np.int64), np.zeros(8, np.int64),
                                                                      np.array([32767, 0]))).to_bytes()]
    with pytest.raises(CorruptRecordError, match="frame 0"):
        IFrame.from_body(hostile, head, "frame 0", 11)


def test_a_stream_with_modelled_grids_reads_back_through_the_reader():
    from tests.format.golden.make_golden import checkerboard_model

    head = header(48, 32)
    buffer = io.BytesIO()
    writer = StreamWriter(buffer, head)
    writer.write_frame(iframe(48, 32, checkerboard_model()))
    writer.close()
    reader = StreamReader(io.BytesIO(buffer.getvalue()), "mem")
    assert reader.version == VERSION and reader.read_frame(0).context_model == checkerboard_model()


def test_a_model_outside_its_integer_ranges_is_refused_not_wrapped():
    model = random_model(3)
    assert ContextModel.from_bytes(model.to_bytes(), "test") == model
    weights = list(model.weights)
    weights[1] = weights[1].copy()
    weights[1][0, 0] = 128
    with pytest.raises(ValueError, match="layer 1: a weight of .* outside \\[-128, 127\\]"):
        ContextModel(tuple(weights), model.biases).to_bytes()
    biases = list(model.biases)
    biases[2] = biases[2].copy()
    biases[2][0] = -32769
    with pytest.raises(ValueError, match="layer 2: a bias"):
        ContextModel(model.weights, tuple(biases)).to_bytes()
