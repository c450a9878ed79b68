"""Frozen sentence encoders: the offline MiniLM, the caches, and the errors for missing HF models."""

import hashlib
import sys
import types

import numpy as np
import pytest
import torch

from spread.models.text import (
    TextCacheError,
    TextEncoder,
    TextEncoderUnavailable,
    get_text_encoder,
    standardize_over_suite,
)

torch.set_num_threads(1)

KETCHUP = "pick up the ketchup and place it in the basket"
SAUCE = "pick up the tomato sauce and put it in the basket"
DRAWER = "open the top drawer of the cabinet"


class CountingEncoder(TextEncoder):
    """A deterministic stand-in that counts how often it really embeds (to test the caches)."""

    name = "counting"
    dim = 4

    def __init__(self, cache_dir=None):
        super().__init__(cache_dir)
        self.embedded: list[str] = []

    def _embed(self, texts):
        self.embedded.extend(texts)
        digests = [np.frombuffer(hashlib.sha256(t.encode()).digest()[:4], dtype=np.uint8) for t in texts]
        return np.stack(digests) / 255.0


@pytest.fixture(scope="module")
def minilm():
    return get_text_encoder("minilm")


def test_minilm_embeddings_are_deterministic_normalised_float32(minilm):
    assert minilm.name == "minilm" and minilm.dim == 384
    out = minilm.encode([KETCHUP, DRAWER])
    assert out.dtype == torch.float32 and out.shape == (2, 384)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(2))
    fresh = get_text_encoder("minilm")  # a second model instance, no shared cache
    torch.testing.assert_close(fresh.encode([KETCHUP, DRAWER]), out, rtol=0, atol=1e-5)


def test_minilm_similar_instructions_are_closer(minilm):
    ketchup, sauce, drawer = minilm.encode([KETCHUP, SAUCE, DRAWER])
    assert ketchup @ sauce > ketchup @ drawer + 0.1
    assert ketchup @ sauce > sauce @ drawer + 0.1


def test_memory_cache_embeds_each_instruction_once():
    encoder = CountingEncoder()
    first = encoder.encode(["a", "b", "a"])
    second = encoder.encode(["b", "c"])
    assert encoder.embedded == ["a", "b", "c"]
    torch.testing.assert_close(first[0], first[2])
    torch.testing.assert_close(first[1], second[0])
    assert encoder.encode([]).shape == (0, 4)


def test_disk_cache_is_reused_by_a_new_encoder(tmp_path):
    writer = CountingEncoder(cache_dir=tmp_path)
    expected = writer.encode([KETCHUP, DRAWER])
    files = sorted((tmp_path / "counting").iterdir())
    assert len(files) == 2 and all(f.suffix == ".npy" for f in files)  # no temporary files left
    reader = CountingEncoder(cache_dir=tmp_path)
    torch.testing.assert_close(reader.encode([DRAWER, KETCHUP]), expected.flip(0))
    assert reader.embedded == []


@pytest.mark.parametrize(
    "content",
    [b"not a numpy file", None],
    ids=["garbage", "wrong-shape"],
)
def test_corrupt_disk_cache_names_the_file(tmp_path, content):
    CountingEncoder(cache_dir=tmp_path).encode([KETCHUP])
    (path,) = (tmp_path / "counting").iterdir()
    if content is None:
        np.save(path, np.zeros(3, dtype=np.float32))
    else:
        path.write_bytes(content)
    with pytest.raises(TextCacheError, match=path.name):
        CountingEncoder(cache_dir=tmp_path).encode([KETCHUP])


def test_encode_rejects_a_bare_string():
    with pytest.raises(TypeError, match="list of strings"):
        CountingEncoder().encode(KETCHUP)


def test_unknown_encoder_name():
    with pytest.raises(ValueError, match="unknown text encoder 'gpt9'.*minilm"):
        get_text_encoder("gpt9")


@pytest.mark.parametrize("name", ["clip", "bert"])
def test_hf_encoders_without_transformers_say_how_to_get_it(monkeypatch, name):
    monkeypatch.setitem(sys.modules, "transformers", None)  # makes `import transformers` fail
    with pytest.raises(TextEncoderUnavailable, match=r'pip install "\.\[hf\]"') as info:
        get_text_encoder(name)
    assert "transformers" in str(info.value) and "Hugging Face cache" in str(info.value)


def test_hf_encoder_without_weights_says_how_to_get_them(monkeypatch, tmp_path):
    pytest.importorskip("transformers")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")  # never reach for the network in a test
    with pytest.raises(TextEncoderUnavailable, match="bert-base-cased") as info:
        get_text_encoder("bert", hf_cache_dir=tmp_path)  # an empty cache
    assert 'pip install ".[hf]"' in str(info.value) and "Hugging Face cache" in str(info.value)


def _fake_transformers(calls: list) -> types.ModuleType:
    """Just enough of `transformers` to run the bert/clip recipes without weights."""

    class Tokenizer:
        @classmethod
        def from_pretrained(cls, model_id, cache_dir=None, local_files_only=False):
            calls.append(("tokenizer", model_id, local_files_only))
            return cls()

        def __call__(self, texts, max_length, padding, truncation, return_tensors):
            calls.append(("tokenize", max_length, padding))
            ids = torch.tensor([[len(t), 1] for t in texts])
            return {"input_ids": ids, "attention_mask": torch.ones_like(ids)}

    class Model:
        @classmethod
        def from_pretrained(cls, model_id, cache_dir=None, local_files_only=False):
            calls.append(("model", model_id, local_files_only))
            return cls()

        def eval(self):
            return self

        def __call__(self, input_ids, attention_mask):
            return {"pooler_output": input_ids[:, :1].float().expand(-1, 768)}

        def get_text_features(self, input_ids, attention_mask):
            return input_ids[:, :1].float().expand(-1, 512)

    return types.SimpleNamespace(AutoTokenizer=Tokenizer, AutoModel=Model, CLIPModel=Model)


@pytest.mark.parametrize("name, dim", [("bert", 768), ("clip", 512)])
def test_hf_encoders_follow_libero_recipe(monkeypatch, name, dim):
    calls: list = []
    monkeypatch.setitem(sys.modules, "transformers", _fake_transformers(calls))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    encoder = get_text_encoder(name)
    out = encoder.encode(["ab", "abc"])
    assert encoder.dim == dim and out.shape == (2, dim) and out.dtype == torch.float32
    assert out[:, 0].tolist() == [2.0, 3.0]
    assert all(call[2] is True for call in calls if call[0] in ("tokenizer", "model"))  # local cache only
    assert ("tokenize", 25, "max_length") in calls  # LIBERO: 25 tokens, padded


def test_standardize_over_suite_matches_float64_reference(minilm):
    from spread.benchmarks import get_benchmark

    bench = get_benchmark("tabletop_spatial")
    raw = minilm.encode([bench.task(k).language for k in range(bench.n_tasks)])
    out = standardize_over_suite(raw)
    ref = raw.double().numpy()
    ref = ref - ref.mean(0)
    ref /= np.sqrt((ref**2).sum(1).mean())
    np.testing.assert_allclose(out.numpy(), ref, rtol=0, atol=1e-6)
    # left/right of the plate were 0.997 alike, 0.08 apart; now 3x as far apart, on unit-RMS vectors
    assert float(raw[0] @ raw[1]) > 0.99 and float((raw[0] - raw[1]).norm()) < 0.1
    assert float((out[0] - out[1]).norm()) > 0.2
    torch.testing.assert_close(out.pow(2).sum(1).mean(), torch.tensor(1.0))


@pytest.mark.parametrize(
    "embeddings, message",
    [(torch.ones(1, 4), "n >= 2"), (torch.ones(3), "n >= 2"), (torch.ones(3, 4), "one point")],
)
def test_standardize_over_suite_rejects_what_it_cannot_standardize(embeddings, message):
    with pytest.raises(ValueError, match=message):
        standardize_over_suite(embeddings)
