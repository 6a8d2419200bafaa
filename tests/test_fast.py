"""abot_core.fast against the reference FAST processor re-implemented in tests/fast_reference.py
(scipy DCT + the tokenizers package, from facts.md § 3).

Peer: ReferenceFast. Tolerances: token ids and tokenizer files identical; decoded actions
≤ 1e-12 apart; the quantisation bound per DCT coefficient is 1/(2·scale) (+1e-12).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from fast_reference import ReferenceFast, byte_level_bpe, synthetic_chunks
from scipy.fft import dct
from tokenizers import ByteLevelBPETokenizer

import abot_core
from abot_core.fast import FastTokenizer

SHAPES = [(50, 14), (16, 14), (10, 7)]
N_FIT = 1200  # chunks per shape for fitting and for the id comparison


@pytest.fixture(scope="module", params=SHAPES, ids=lambda s: f"{s[0]}x{s[1]}")
def fitted(request: pytest.FixtureRequest):
    t, d = request.param
    chunks = synthetic_chunks(N_FIT, t, d, seed=t * 100 + d)  # (N, T, D)
    return chunks, ReferenceFast.fit(chunks), FastTokenizer.fit(chunks)


def test_reference_builds_what_byte_level_bpe_tokenizer_builds():
    # The peer's untrained pipeline equals the one the original processor takes from
    # tokenizers.ByteLevelBPETokenizer(); only then does comparing against it mean anything.
    ours = json.loads(byte_level_bpe().to_str())
    theirs = json.loads(ByteLevelBPETokenizer()._tokenizer.to_str())
    assert ours == theirs


def test_fit_matches_reference(fitted, tmp_path: Path):
    chunks, ref, ours = fitted
    assert ours.min_token == ref.min_token
    assert (ours.time_horizon, ours.action_dim) == chunks.shape[1:]
    assert (ours.scale, ours.vocab_size) == (10.0, 1024)
    ref.save(tmp_path / "ref")
    ours.save(tmp_path / "ours")
    ref_json = (tmp_path / "ref" / "tokenizer.json").read_text()
    ours_json = (tmp_path / "ours" / "tokenizer.json").read_text()
    assert json.loads(ours_json)["model"]["vocab"] == json.loads(ref_json)["model"]["vocab"]
    assert json.loads(ours_json)["model"]["merges"] == json.loads(ref_json)["model"]["merges"]
    assert ours_json == ref_json
    for name in ["processor_config.json", "tokenizer_config.json", "special_tokens_map.json"]:
        assert json.loads((tmp_path / "ours" / name).read_text()) == json.loads(
            (tmp_path / "ref" / name).read_text()
        ), name


def test_encode_and_decode_match_reference(fitted):
    chunks, ref, ours = fitted
    t, d = chunks.shape[1:]
    ids = ours.encode(chunks)
    assert ids == ref.encode(chunks)
    # The BPE compresses: far fewer ids than coefficients.
    assert sum(map(len, ids)) < 0.5 * chunks.size
    ref_actions, ok = ref.decode(ids, t, d)
    assert ok.all()
    actions = ours.decode(ids, t, d)
    assert actions.dtype == np.float64 and actions.shape == chunks.shape
    np.testing.assert_allclose(actions, ref_actions, rtol=0, atol=1e-12)


def has_tie(x: np.ndarray, scale: float) -> np.ndarray:
    """Per chunk: does some scaled DCT coefficient sit within 1e-9 of a half-integer? There
    round-half-to-even depends on the last bit of scipy's FFT, which ours reproduces."""
    frac = np.abs(dct(x, axis=1, norm="ortho") * scale) % 1.0
    return (np.abs(frac - 0.5) < 1e-9).any(axis=(1, 2))


def test_unseen_chunks_match_reference(fitted):
    chunks, ref, ours = fitted
    t, d = chunks.shape[1:]
    fresh = synthetic_chunks(300, t, d, seed=7) * 0.9  # a ±0.9 gripper makes some ties
    ref_ids = ref.encode(fresh)
    _, spelled = ref.decode(ref_ids, t, d)
    # A few fresh chunks hold a coefficient whose bytes never occurred at fit: the reference
    # drops those bytes and returns ids that no longer decode; ours refuses to encode them.
    assert spelled.mean() > 0.95
    for i in np.flatnonzero(~spelled):
        with pytest.raises(abot_core.AbotError, match=r"chunk 0: rounded coefficient .* never saw"):
            ours.encode(fresh[i])
    # Ties included: a ±0.9 gripper puts coefficients exactly on half-integers at T = 16.
    if t == 16:
        assert has_tie(fresh[spelled], ours.scale).mean() > 0.1
    ids = ours.encode(fresh[spelled])
    assert ids == [r for r, k in zip(ref_ids, spelled, strict=True) if k]
    np.testing.assert_allclose(ours.decode(ids, t, d), ref.decode(ids, t, d)[0], rtol=0, atol=1e-12)


def test_one_chunk_and_float32(fitted):
    chunks, _, ours = fitted
    assert ours.encode(chunks[3]) == ours.encode(chunks[3:4])
    # float32 input is widened to float64 exactly, so it tokenizes as its float64 value.
    c32 = chunks[:20].astype(np.float32)
    assert ours.encode(c32) == ours.encode(c32.astype(np.float64))
    # Non-contiguous input.
    view = np.asfortranarray(chunks[:20])
    assert ours.encode(view) == ours.encode(chunks[:20])


def test_quantisation_error_per_coefficient(fitted):
    chunks, _, ours = fitted
    t, d = chunks.shape[1:]
    x = chunks[:200]
    y = ours.decode(ours.encode(x), t, d)
    err = np.abs(dct(y, axis=1, norm="ortho") - dct(x, axis=1, norm="ortho"))
    assert err.max() <= 1 / (2 * ours.scale) + 1e-12
    # Time domain, per dim: ‖x − y‖₂ ≤ √T / (2·scale) (orthonormal transform).
    assert np.sqrt(((x - y) ** 2).sum(axis=1)).max() <= np.sqrt(t) / (2 * ours.scale) + 1e-12


@pytest.mark.parametrize("scale", [8.0, 20.0])
def test_other_scales_match_reference(scale: float, tmp_path: Path):
    chunks = synthetic_chunks(400, 16, 7, seed=11)
    ref = ReferenceFast.fit(chunks, scale=scale, vocab_size=512)
    ours = FastTokenizer.fit(chunks, scale=scale, vocab_size=512)
    assert ours.min_token == ref.min_token
    assert ours.encode(chunks) == ref.encode(chunks)
    ref.save(tmp_path / "r")
    ours.save(tmp_path / "o")
    assert (tmp_path / "r/tokenizer.json").read_text() == (
        tmp_path / "o/tokenizer.json"
    ).read_text()


def tie_prone(n: int, t: int, seed: int) -> np.ndarray:
    """Chunks with step-like dims (a 0/1 gripper, a constant 0.5, a ±1 gripper) whose scaled
    DCT coefficients often fall exactly on half-integers."""
    x = synthetic_chunks(n, t, 8, seed=seed)
    x[..., 5] = (x[..., -1] + 1) / 2
    x[..., 6] = 0.5
    return x


@pytest.mark.parametrize("scale", [5.0, 10.0])
def test_coefficients_are_scipys_to_the_last_bit(scale: float):
    """Our DCT is scipy's algorithm operation for operation, so every rounded coefficient,
    exact ties included, equals numpy's around(scipy dct · scale): checked for every T up to
    64 and some longer ones on tie-prone data (the test fails if the data had no ties)."""
    ties = 0
    for t in [*range(1, 65), 80, 100, 128, 150, 190]:
        x = tie_prone(60, t, seed=t)
        exact = dct(x, axis=1, norm="ortho") * scale
        ties += int((np.abs(np.abs(exact % 1.0) - 0.5) < 1e-9).sum())
        ours = FastTokenizer.fit(x, scale=scale)
        y = ours.decode(ours.encode(x), t, 8)
        mine = np.around(dct(y, axis=1, norm="ortho") * scale)  # recovers our integers
        np.testing.assert_array_equal(mine, np.around(exact), err_msg=f"T = {t}")
    assert ties > 50


def test_ties_give_the_references_ids():
    for t in (16, 64):
        x = tie_prone(300, t, seed=3)
        assert has_tie(x, 10.0).mean() > 0.1
        ref, ours = ReferenceFast.fit(x), FastTokenizer.fit(x)
        assert ours.encode(x) == ref.encode(x)


def test_bluestein_lengths_still_round_trip():
    """T = 191 is the first length where pocketfft uses Bluestein's algorithm, which ours does
    not reproduce; a cosine sum stands in (equal to scipy's except possibly at exact ties)."""
    x = synthetic_chunks(40, 191, 3, seed=1)
    ours = FastTokenizer.fit(x)
    y = ours.decode(ours.encode(x), 191, 3)
    assert np.abs(dct(y, axis=1, norm="ortho") - dct(x, axis=1, norm="ortho")).max() <= 0.05 + 1e-12


def test_files_load_across(fitted, tmp_path: Path):
    chunks, ref, ours = fitted
    t, d = chunks.shape[1:]
    sample = chunks[::7]
    ref.save(tmp_path / "ref")
    ours.save(tmp_path / "ours")
    ours_from_ref = FastTokenizer.load(tmp_path / "ref")
    ref_from_ours = ReferenceFast.load(tmp_path / "ours")
    expected = ref.encode(sample)
    assert ours_from_ref.encode(sample) == expected
    assert ref_from_ours.encode(sample) == expected
    assert ours_from_ref.min_token == ref.min_token
    assert (ours_from_ref.time_horizon, ours_from_ref.action_dim) == (t, d)
    np.testing.assert_allclose(
        ref_from_ours.decode(expected, t, d)[0], ours.decode(expected, t, d), atol=1e-12
    )
    # str paths work too.
    assert FastTokenizer.load(str(tmp_path / "ours")).encode(sample) == expected


def test_reference_file_without_t_and_d(fitted, tmp_path: Path):
    # The reference's fit leaves time_horizon and action_dim null unless asked for them.
    chunks, fitted_ref, _ = fitted
    ref = ReferenceFast(
        fitted_ref.tokenizer, scale=fitted_ref.scale, min_token=fitted_ref.min_token
    )
    ref.save(tmp_path)
    config = json.loads((tmp_path / "processor_config.json").read_text())
    config["scale"] = 10  # the reference writes its default as an int
    (tmp_path / "processor_config.json").write_text(json.dumps(config))
    ours = FastTokenizer.load(tmp_path)
    assert ours.time_horizon is None and ours.action_dim is None and ours.scale == 10.0
    assert ours.encode(chunks[:5]) == ref.encode(chunks[:5])


def test_strict_decode_errors_name_chunk_and_fault(fitted):
    chunks, ref, ours = fitted
    t, d = chunks.shape[1:]
    ids = ours.encode(chunks[:4])
    bad = [list(r) for r in ids]
    bad[2] = bad[2][:-1]
    with pytest.raises(
        abot_core.AbotError,
        match=rf"tokens\[2\]: decodes to \d+ coefficients, "
        rf"expected T·D = {t}·{d} = {t * d}",
    ):
        ours.decode(bad, t, d)
    # The reference silently returns zeros for the same input.
    ref_out, ok = ref.decode(bad, t, d)
    assert not ok[2] and not ref_out[2].any()

    bad = [list(r) for r in ids]
    bad[1][0] = -5
    with pytest.raises(ValueError, match=r"tokens\[1\]: id -5 at position 0 is negative"):
        ours.decode(bad, t, d)
    bad[1][0] = ours.bpe_vocab_size
    with pytest.raises(ValueError, match=r"tokens\[1\]: .*outside the vocabulary"):
        ours.decode(bad, t, d)
    bad[1][0] = 2**70
    with pytest.raises(ValueError, match=r"tokens\[1\]: .*outside the vocabulary"):
        ours.decode(bad, t, d)
    with pytest.raises(ValueError, match=r"tokens\[0\]"):
        ours.decode(ids, t + 1, d)


def test_strict_decode_rejects_invalid_utf8():
    # A range above 127 makes two-byte characters, whose bytes BPE may split across tokens.
    chunks = synthetic_chunks(300, 16, 7, seed=13)
    ours = FastTokenizer.fit(chunks, scale=40.0)
    assert ours.decode(ours.encode(chunks[:5]), 16, 7).shape == (5, 16, 7)

    def breaks_utf8(i: int) -> bool:
        try:
            ours.decode([[i]], 1, 1)
        except abot_core.AbotError as e:
            return "not valid UTF-8" in str(e)
        return False

    lone = next(i for i in range(ours.bpe_vocab_size) if breaks_utf8(i))
    ids = ours.encode(chunks[:2])
    with pytest.raises(abot_core.AbotError, match=r"tokens\[1\]: the bytes .* not valid UTF-8"):
        ours.decode([ids[0], [lone, *ids[1]]], 16, 7)
    _, valid = ours.decode([ids[0], [lone, *ids[1]]], 16, 7, strict=False)
    assert valid.tolist() == [True, False]


def test_relaxed_decode_pads_truncates_and_flags(fitted):
    chunks, _, ours = fitted
    t, d = chunks.shape[1:]
    ids = ours.encode(chunks[:4])
    strict = ours.decode(ids, t, d)
    rows = [ids[0], ids[1][: len(ids[1]) // 2], [-1, *ids[2], 10**9], ids[3] + ids[3]]
    actions, valid = ours.decode(rows, t, d, strict=False)
    assert actions.shape == (4, t, d) and actions.dtype == np.float64
    assert valid.dtype == np.bool_ and valid.tolist() == [True, False, False, False]
    np.testing.assert_array_equal(actions[0], strict[0])
    np.testing.assert_array_equal(actions[2], strict[2])  # unknown ids are skipped
    np.testing.assert_array_equal(actions[3], strict[3])  # truncated to T·D
    assert np.isfinite(actions).all()
    # Overflowing ints are skipped as unknown ids.
    actions, valid = ours.decode([[2**80, *ids[0]]], t, d, strict=False)
    assert not valid[0]
    np.testing.assert_array_equal(actions[0], strict[0])


def test_empty_batches(fitted):
    chunks, _, ours = fitted
    t, d = chunks.shape[1:]
    assert ours.encode(np.zeros((0, t, d))) == []
    assert ours.decode([], t, d).shape == (0, t, d)
    actions, valid = ours.decode([], t, d, strict=False)
    assert actions.shape == (0, t, d) and valid.shape == (0,)


def test_bad_chunks():
    chunks = synthetic_chunks(50, 10, 7, seed=3)
    tok = FastTokenizer.fit(chunks)
    bad = chunks.copy()
    bad[4, 2, 5] = np.nan
    with pytest.raises(abot_core.AbotError, match=r"chunks: chunk 4, element \(2, 5\) is NaN"):
        tok.encode(bad)
    with pytest.raises(abot_core.AbotError, match=r"chunk 4, element \(2, 5\) is NaN"):
        FastTokenizer.fit(bad)
    bad[4, 2, 5] = -np.inf
    with pytest.raises(ValueError, match=r"chunk 4, element \(2, 5\) is -inf"):
        tok.encode(bad)
    with pytest.raises(ValueError, match=r"chunks: expected shape \(N, T, D\) or \(T, D\), got"):
        tok.encode(np.zeros(7))
    with pytest.raises(ValueError, match=r"chunks: expected shape \(N, T, D\), got \(10, 7\)"):
        FastTokenizer.fit(chunks[0])
    with pytest.raises(ValueError, match="at least one chunk"):
        FastTokenizer.fit(np.zeros((0, 10, 7)))
    with pytest.raises(ValueError, match="at least 1"):
        tok.encode(np.zeros((3, 0, 7)))
    with pytest.raises(TypeError, match="chunks: expected a float32 or float64 array"):
        tok.encode(np.zeros((2, 10, 7), dtype=np.int64))
    with pytest.raises(TypeError, match="chunks"):
        tok.encode("abc")
    with pytest.raises(ValueError, match="too large to tokenize"):
        tok.encode(np.full((10, 7), 1e300))
    with pytest.raises(ValueError, match="cannot be encoded"):
        tok.encode(np.full((10, 7), 50.0))


def test_bad_fit_parameters():
    chunks = synthetic_chunks(30, 10, 7, seed=4)
    with pytest.raises(abot_core.AbotError, match=r"vocab_size: the rounded coefficients span"):
        FastTokenizer.fit(chunks, scale=1000.0, vocab_size=64)
    with pytest.raises(ValueError, match="vocab_size: must be in 1..="):
        FastTokenizer.fit(chunks, vocab_size=0)
    with pytest.raises(ValueError, match="vocab_size: must be in 1..="):
        FastTokenizer.fit(chunks, vocab_size=-3)
    with pytest.raises(ValueError, match="scale: must be positive and finite"):
        FastTokenizer.fit(chunks, scale=0.0)
    with pytest.raises(ValueError, match="scale: must be positive and finite"):
        FastTokenizer.fit(chunks, scale=float("nan"))


def test_bad_tokens():
    tok = FastTokenizer.fit(synthetic_chunks(30, 10, 7, seed=5))
    with pytest.raises(TypeError, match="tokens: expected a list of lists"):
        tok.decode("abc", 10, 7)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="tokens: expected a list of lists"):
        tok.decode(5, 10, 7)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"tokens\[0\] must be a list of ints"):
        tok.decode([3], 10, 7)  # type: ignore[list-item]
    with pytest.raises(TypeError, match=r"tokens\[0\]\[1\] must be an int, got float"):
        tok.decode([[1, 2.5]], 10, 7)  # type: ignore[list-item]
    for strict in (True, False):
        with pytest.raises(TypeError, match=r"tokens\[0\]\[2\] must be an int token id, got bool"):
            tok.decode([[1, 2, True]], 10, 7, strict=strict)
    with pytest.raises(ValueError, match="time_horizon: must be at least 1, got 0"):
        tok.decode([[1]], 0, 7)
    with pytest.raises(ValueError, match="action_dim: must be at least 1, got -2"):
        tok.decode([[1]], 10, -2)
    # Integer arrays and tuples are fine.
    ids = tok.encode(synthetic_chunks(2, 10, 7, seed=6))
    arr = np.array(ids[0], dtype=np.int64)
    np.testing.assert_array_equal(tok.decode([arr], 10, 7), tok.decode([tuple(ids[0])], 10, 7))


def test_bad_files(tmp_path: Path):
    tok = FastTokenizer.fit(synthetic_chunks(30, 10, 7, seed=8))
    with pytest.raises(ValueError, match="processor_config.json"):
        FastTokenizer.load(tmp_path / "missing")
    tok.save(tmp_path)
    (tmp_path / "tokenizer.json").write_text("{]")
    with pytest.raises(abot_core.AbotError, match=r"tokenizer\.json: not JSON"):
        FastTokenizer.load(tmp_path)
    (tmp_path / "tokenizer.json").unlink()
    with pytest.raises(ValueError, match=r"tokenizer\.json"):
        FastTokenizer.load(tmp_path)
    tok.save(tmp_path)
    config = tmp_path / "processor_config.json"
    config.write_text(json.dumps({"scale": 10, "vocab_size": 1024}))
    with pytest.raises(ValueError, match=r"processor_config\.json: .*min_token"):
        FastTokenizer.load(tmp_path)
    config.write_text("[]")
    with pytest.raises(ValueError, match=r"processor_config\.json: expected a JSON object"):
        FastTokenizer.load(tmp_path)
    tok.save(tmp_path)
    (tmp_path / "tokenizer_config.json").write_text("not json")
    with pytest.raises(ValueError, match=r"tokenizer_config\.json: not valid JSON"):
        FastTokenizer.load(tmp_path)
    with pytest.raises(TypeError, match="directory: expected a path"):
        tok.save(3)  # type: ignore[arg-type]

    def edited_tokenizer(edit) -> Path:
        tok.save(tmp_path)
        path = tmp_path / "tokenizer.json"
        data = json.loads(path.read_text())
        edit(data)
        path.write_text(json.dumps(data))
        return tmp_path

    normalizer = {"type": "Replace", "pattern": {"String": " "}, "content": "!"}
    with pytest.raises(ValueError, match=r"tokenizer\.json: has a normalizer"):
        FastTokenizer.load(edited_tokenizer(lambda d: d.update(normalizer=normalizer)))
    with pytest.raises(ValueError, match=r"tokenizer\.json: model\.dropout is set"):
        FastTokenizer.load(edited_tokenizer(lambda d: d["model"].update(dropout=0.9)))

    def sparse(d):
        vocab = d["model"]["vocab"]
        vocab[max(vocab, key=vocab.get)] = 4_000_000_000

    with pytest.raises(ValueError, match="vocabulary ids are not 0"):
        FastTokenizer.load(edited_tokenizer(sparse))
    tok.save(tmp_path)
    good = json.loads(config.read_text())
    for key, value, words in [
        ("min_token", 2**63 - 1, "magnitude <= 2"),
        ("vocab_size", 10**15, "vocab_size"),
    ]:
        config.write_text(json.dumps({**good, key: value}))
        with pytest.raises(ValueError, match=words):
            FastTokenizer.load(tmp_path)
    config.write_text(json.dumps(good))
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(ValueError, match="file"):
        tok.save(blocker)


def test_properties_and_repr():
    tok = FastTokenizer.fit(synthetic_chunks(30, 10, 7, seed=9), scale=8.0, vocab_size=300)
    assert tok.scale == 8.0 and tok.vocab_size == 300
    assert tok.time_horizon == 10 and tok.action_dim == 7
    assert 0 < tok.bpe_vocab_size <= 301
    assert repr(tok).startswith("FastTokenizer(scale=8.0, vocab_size=300, min_token=")
    with pytest.raises(AttributeError):
        tok.scale = 3.0  # type: ignore[misc]


def test_huge_shapes_are_errors_not_allocations():
    tok = FastTokenizer.fit(synthetic_chunks(30, 10, 7, seed=8))
    for t, d in [(10**5, 1), (2**32 + 1, 1), (1, 2**40), (1, 2**61)]:
        with pytest.raises(ValueError, match="beyond this tokenizer's limits"):
            tok.decode([[1]], t, d)
    with pytest.raises(ValueError, match="beyond this tokenizer's limits"):
        tok.encode(np.zeros((1, 100_000, 1)))


def test_parallel_and_serial_agree():
    chunks = synthetic_chunks(400, 16, 14, seed=10)
    tok = FastTokenizer.fit(chunks)
    ids = tok.encode(chunks)
    parallel = tok.decode(ids, 16, 14)  # 400 chunks: above the parallel threshold
    abot_core.set_parallelism(False)
    try:
        assert tok.encode(chunks) == ids
        np.testing.assert_array_equal(tok.decode(ids, 16, 14), parallel)
        serial = FastTokenizer.fit(chunks)
    finally:
        abot_core.set_parallelism(True)
    assert serial.encode(chunks) == ids


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_works_in_a_forked_child():
    chunks = synthetic_chunks(200, 10, 7, seed=12)
    tok = FastTokenizer.fit(chunks)  # starts the pools in the parent
    ids = tok.encode(chunks)
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        try:
            again = FastTokenizer.fit(chunks).encode(chunks) == ids
            os.write(w, b"1" if again else b"0")
        finally:
            os._exit(0)
    os.close(w)
    _, status = os.waitpid(pid, 0)
    assert os.read(r, 1) == b"1" and status == 0


def test_pickles_for_spawned_workers():
    import pickle

    chunks = synthetic_chunks(50, 10, 7, seed=21)
    tok = FastTokenizer.fit(chunks)
    back = pickle.loads(pickle.dumps(tok))
    assert back.encode(chunks) == tok.encode(chunks)
    assert (back.scale, back.vocab_size, back.min_token) == (
        tok.scale,
        tok.vocab_size,
        tok.min_token,
    )
    assert (back.time_horizon, back.action_dim) == (10, 7)
    with pytest.raises(ValueError, match="<state>: missing tokenizer"):
        FastTokenizer._from_state('{"processor_config": {}}')
