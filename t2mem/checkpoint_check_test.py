"""Hostile checkpoints: every malformed ``config.json``, ``norm_stats.json`` and ``model.safetensors``
is refused by ``load`` as a ``CheckpointError`` naming the file, the field, what was expected and
what was found, before anything is allocated (tiny config).

Each case copies the saved checkpoint's JSON files into a fresh directory (the weights linked, not
copied, when they are left alone) and damages one thing.
"""

from __future__ import annotations

import json
import math
import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch

from t2mem import checkpoint, checkpoint_check
from t2mem.checkpoint import CheckpointError
from t2mem.config import PolicyConfig, get_config
from t2mem.normalize import FieldStats, NormStats
from t2mem.testing import tiny_policy, torch_threads


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> Path:
    policy = tiny_policy(3)
    policy.norm_stats = NormStats(
        state=FieldStats(q01=(-1.0, -2.0, -3.0, -4.0, -5.0), q99=(1.0, 2.0, 3.0, 4.0, 5.0)),
        actions=FieldStats(q01=(-0.5,) * 5, q99=(0.5, 1.0, 1.5, 2.0, 2.5)),
        mode="quantile",
    )
    return checkpoint.save(policy, tmp_path_factory.mktemp("ckpt") / "tiny")


def variant(saved: Path, tmp_path: Path, *, config: bytes | None = None, norm: bytes | None = None,
            weights: bytes | None = None) -> Path:  # fmt: skip
    """A checkpoint directory: ``saved``'s files, any of them replaced by the bytes given."""
    out = tmp_path / "variant"
    out.mkdir()
    for name, raw in (("config.json", config), ("norm_stats.json", norm)):
        (out / name).write_bytes(raw if raw is not None else (saved / name).read_bytes())
    if weights is None:
        (out / "model.safetensors").symlink_to(saved / "model.safetensors")
    else:
        (out / "model.safetensors").write_bytes(weights)
    return out


def refused(path: Path, file: str, field: str, *expected: str) -> CheckpointError:
    """Load ``path``; it must be refused as a CheckpointError on ``file`` / ``field`` whose
    message holds every string of ``expected``."""
    with pytest.raises(CheckpointError) as err:
        checkpoint.load(path)
    e = err.value
    assert Path(e.path).name == file, str(e)
    assert e.field == field, str(e)
    message = str(e)
    assert message.startswith(f"{e.path}: {field}: expected "), message
    for part in expected:
        assert part in message, (part, message)
    return e


def put(dotted: str, value: Any) -> Callable[[dict], None]:
    """An edit of config.json's document setting ``dotted`` (``config.vision.patch_size``)."""

    def edit(doc: dict) -> None:
        *parents, last = dotted.split(".")
        for p in parents:
            doc = doc[p]
        doc[last] = value

    return edit


def drop(dotted: str) -> Callable[[dict], None]:
    def edit(doc: dict) -> None:
        *parents, last = dotted.split(".")
        for p in parents:
            doc = doc[p]
        del doc[last]

    return edit


def both(*edits: Callable[[dict], None]) -> Callable[[dict], None]:
    def edit(doc: dict) -> None:
        for e in edits:
            e(doc)

    return edit


def edited(saved: Path, name: str, edit: Callable[[dict], None]) -> bytes:
    doc = json.loads((saved / name).read_text())
    edit(doc)
    return json.dumps(doc).encode()  # NaN / Infinity are written as JSON's extensions


HUGE = {  # over MAX_PARAMETERS, every field within its own bounds
    "config.vlm.width": 16384, "config.vlm.mlp_dim": 65536, "config.vlm.depth": 64, "config.expert.depth": 64,
}  # fmt: skip
CONFIG_CASES = [
    # the eight
    ("patch-size-0", put("config.vision.patch_size", 0), "config.vision.patch_size", "[1, 2048]", "got 0"),
    ("kv-heads-0", both(put("config.vlm.num_kv_heads", 0), put("config.expert.num_kv_heads", 0)),
     "config.vlm.num_kv_heads", "an integer in [1, 256]", "got 0"),
    ("num-tokens-neg", put("config.memory.num_tokens", -1), "config.memory.num_tokens", "[1, 256]", "got -1"),
    ("unknown-tokenizer", put("config.tokenizer", "spm-x"), "config.tokenizer", "one of ['bytes', 'gemma']",
     "got 'spm-x'"),
    ("image-size-neg", put("config.vision.image_size", -64), "config.vision.image_size", "[1, 2048]"),
    ("depth-huge", both(put("config.vlm.depth", 100000), put("config.expert.depth", 100000)),
     "config.vlm.depth", "an integer in [1, 64]", "got 100000"),
    # types
    ("bool-for-int", put("config.horizon", True), "config.horizon", "an integer", "got True"),
    ("float-for-int", put("config.horizon", 1.5), "config.horizon", "an integer", "got 1.5"),
    ("string-for-int", put("config.horizon", "64"), "config.horizon", "an integer", "got '64'"),
    ("string-for-float", put("config.norm_eps", "1e-6"), "config.norm_eps", "a number"),
    ("string-for-bool", put("config.memory.adaptive", "yes"), "config.memory.adaptive", "true or false"),
    ("int-for-name", put("config.name", 7), "config.name", "a string", "got 7"),
    ("list-for-cameras", put("config.cameras", "front"), "config.cameras", "a list", "got 'front'"),
    ("list-for-vision", put("config.vision", []), "config.vision", "an object", "got list"),
    ("list-for-config", put("config", []), "config", "an object", "got list"),
    # bounds
    ("horizon-huge", put("config.horizon", 10**6), "config.horizon", "[1, 1024]"),
    ("num-steps-0", put("config.num_steps", 0), "config.num_steps", "[1, 1000]"),
    ("vocab-0", put("config.vocab_size", 0), "config.vocab_size", "[1, 1048576]"),
    ("vocab-huge", put("config.vocab_size", 10**12), "config.vocab_size", "[1, 1048576]"),
    ("prompt-0", put("config.max_prompt_tokens", 0), "config.max_prompt_tokens", "[1, 4096]"),
    ("proprio-0", put("config.proprio_dim", 0), "config.proprio_dim", "[1, 1024]"),
    ("action-pad-0", put("config.action_pad_dim", 0), "config.action_pad_dim", "[1, 1024]"),
    ("proprio-tokens-0", put("config.proprio_tokens", 0), "config.proprio_tokens", "[1, 64]"),
    ("hidden-0", put("config.memory.hidden", 0), "config.memory.hidden", "[1, 16384]"),
    ("width-0", put("config.vision.width", 0), "config.vision.width", "[1, 16384]"),
    ("mlp-0", put("config.expert.mlp_dim", 0), "config.expert.mlp_dim", "[1, 65536]"),
    ("head-dim-odd", both(put("config.vlm.head_dim", 33), put("config.expert.head_dim", 33)),
     "config.vlm.head_dim", "an even integer in [2, 1024]"),
    ("memory-head-dim-odd", put("config.memory.head_dim", 31), "config.memory.head_dim", "an even integer"),
    ("gate-1", put("config.memory.gate_init", 1.0), "config.memory.gate_init", "in (-1, 1)", "got 1.0"),
    ("gate-nan", put("config.memory.gate_init", math.nan), "config.memory.gate_init", "a finite number",
     "got nan"),
    ("alpha-inf", put("config.time_beta_alpha", math.inf), "config.time_beta_alpha", "(0, 1000]", "got inf"),
    ("norm-eps-0", put("config.norm_eps", 0), "config.norm_eps", "(0, 1]"),
    ("rope-neg", put("config.rope_base", -1.0), "config.rope_base", "(0, 1e+12]"),
    ("std-neg", put("config.memory.init_std", -0.02), "config.memory.init_std", "[0, 10]"),
    ("rho-huge", put("config.memory.rho_init", 1e300), "config.memory.rho_init", "[-100, 100]"),
    ("lora-rank-neg", put("config.vlm_lora.rank", -1), "config.vlm_lora.rank", "[0, 1024]"),
    ("lora-alpha-nan", put("config.vlm_lora.alpha", math.nan), "config.vlm_lora.alpha", "a finite number"),
    ("lora-target", put("config.vlm_lora.targets", ["q", "qq"]), "config.vlm_lora.targets",
     "distinct names from ['q', 'k', 'v', 'o', 'gate_up', 'down']"),
    ("lora-no-target", put("config.vlm_lora", {"rank": 4, "targets": []}), "config.vlm_lora.targets",
     "at least one target"),
    ("no-camera", put("config.cameras", []), "config.cameras", "1 to 16 distinct camera names"),
    ("same-camera", put("config.cameras", ["front", "front"]), "config.cameras", "distinct camera names"),
    ("camera-path", put("config.cameras", ["../x", "wrist"]), "config.cameras", "camera names"),
    ("camera-number", put("config.cameras", [1, 2]), "config.cameras", "camera names", "got (1, 2)"),
    ("empty-name", put("config.name", ""), "config.name", "a printable name"),
    ("long-name", put("config.name", "x" * 10_000), "config.name", "a printable name", "..."),
    # relations between fields
    ("not-a-multiple", put("config.vision.image_size", 60), "config.vision.image_size",
     "a multiple of vision.patch_size (16)", "got 60"),
    ("patch-over-image", put("config.vision.patch_size", 128), "config.vision.patch_size",
     "at most vision.image_size"),
    ("vision-heads", put("config.vision.width", 130), "config.vision.width",
     "a multiple of vision.num_heads (4)"),
    ("kv-not-divisor", both(put("config.vlm.num_kv_heads", 3), put("config.expert.num_kv_heads", 3)),
     "config.vlm.num_kv_heads", "a divisor of 4"),
    ("depths-differ", put("config.expert.depth", 3), "config.expert.depth", "vlm.depth (4; joint attention)"),
    ("memory-width", put("config.memory.heads", 3), "config.memory.heads", "expert.width (128), not 96"),
    ("proprio-over-pad", put("config.proprio_dim", 40), "config.proprio_dim", "at most state_pad_dim (32)"),
    ("periods", put("config.time_min_period", 5.0), "config.time_min_period",
     "less than time_max_period (4)"),
    ("image-tokens", both(put("config.vision.image_size", 2048), put("config.vision.patch_size", 16)),
     "config.vision.patch_size", "at most 4096 tokens per image", "= 16384"),
    ("prefix-tokens", both(put("config.vision.image_size", 1024), put("config.vision.patch_size", 16)),
     "config.max_prompt_tokens", "a prefix of at most 8192 tokens", "= 8240"),
    ("parameters", both(*(put(k, v) for k, v in HUGE.items())), "config (parameter count)",
     "at most 10,000,000,000 parameters"),
    ("vocab-under-tokenizer", put("config.vocab_size", 100), "config.vocab_size", ">= 259"),
    # keys
    ("unknown-field", put("config.memory.colour", "red"), "config.memory.colour", "only the keys"),
    ("unknown-top", put("config.colour", "red"), "config.colour", "only the keys"),
    ("unknown-doc-key", put("extra", 1), "extra",
     "only the keys ['config', 'format', 'version', 'weights_dtype']"),
    ("no-vision", drop("config.vision"), "config.vision", "a value (the field has no default)",
     "got missing"),
    ("no-config", drop("config"), "config", "an object", "got missing"),
    ("version", put("version", 3), "version", "one of [1, 2]"),
    ("weights-dtype", put("weights_dtype", "int8"), "weights_dtype", "one of ['float32', 'bfloat16']"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("edit", "field", "expected"),
    [pytest.param(c[1], c[2], c[3:], id=c[0]) for c in CONFIG_CASES],
)
def test_malformed_config_fields_are_refused_by_name(saved, tmp_path, edit, field, expected):
    path = variant(saved, tmp_path, config=edited(saved, "config.json", edit))
    refused(path, "config.json", field, *expected)


def test_a_huge_depth_is_refused_at_once(saved, tmp_path):
    """The issue's ``depth`` 100000 was still loading after 94 s: the bound answers before any
    module is built."""
    edit = both(put("config.vlm.depth", 100000), put("config.expert.depth", 100000))
    path = variant(saved, tmp_path, config=edited(saved, "config.json", edit))
    start = time.perf_counter()
    refused(path, "config.json", "config.vlm.depth")
    assert time.perf_counter() - start < 5.0  # a correctness bound (nothing built), not a speed target


@pytest.mark.parametrize(
    ("raw", "field", "expected"),
    [
        pytest.param(
            b"[" * 100_000 + b"]" * 100_000, "nesting", ("at most 32 deep", "100000 deep"), id="deep"
        ),
        pytest.param(b'{"a": ' * 40 + b"1" + b"}" * 40, "nesting", ("at most 32 deep",), id="deep-objects"),
        pytest.param(
            b'{"version": 1' + b"0" * 5000 + b"}", "json", ("within Python's limits",), id="long-int"
        ),
        pytest.param(b"{not json", "json", ("valid JSON",), id="not-json"),
        pytest.param(b'{"format": "\xff"}', "encoding", ("UTF-8 text",), id="not-utf8"),
        pytest.param(b" " * (1 << 20) + b"{}", "size", ("at most 1,048,576 bytes",), id="oversized"),
        pytest.param(b"[1, 2]", "document", ("an object",), id="a-list"),
    ],
)
def test_unreadable_config_json_is_refused(saved, tmp_path, raw, field, expected):
    refused(variant(saved, tmp_path, config=raw), "config.json", field, *expected)


def test_deep_brackets_inside_strings_do_not_count(saved, tmp_path):
    doc = json.loads((saved / "config.json").read_text())
    doc["config"]["name"] = "[" * 100  # printable, 100 characters: a legal name
    loaded = checkpoint.load(variant(saved, tmp_path, config=json.dumps(doc).encode()))
    assert loaded.cfg.name == "[" * 100


def test_a_file_tokenizer_without_its_file(saved, tmp_path):
    path = variant(saved, tmp_path, config=edited(saved, "config.json", put("config.tokenizer", "gemma")))
    refused(path, "tokenizer.model", "file", "an existing file (config.tokenizer is 'gemma')", "got missing")


def test_every_config_field_has_a_bound():
    """A field added to the config needs its limit (or text check) here, else a checkpoint could
    give it any value."""
    numbers = {n for n, hint in checkpoint_check.leaf_fields().items() if hint in (int, float)}
    others = set(checkpoint_check.leaf_fields()) - numbers
    assert numbers == set(checkpoint_check.LIMITS), "numeric fields without a Limit (or stale limits)"
    bools = {n for n in others if checkpoint_check.leaf_fields()[n] is bool}
    assert others - bools == set(checkpoint_check.TEXT_CHECKS), "text fields without a check"


@pytest.mark.parametrize("name", ["tiny", "small", "reference"])
def test_the_named_configs_are_within_the_limits(name, tmp_path):
    cfg = get_config(name)
    assert checkpoint_check.check_config(cfg.to_dict(), tmp_path / "config.json") == cfg


def _quantile(saved: Path, edit: Callable[[dict], None]) -> bytes:
    return edited(saved, "norm_stats.json", edit)


def _mean_std(std: list[float]) -> bytes:
    return json.dumps(
        {
            "mode": "mean_std",
            "state": {"mean": [0.0] * 5, "std": std},
            "actions": {"mean": [0.0] * 5, "std": [1.0] * 5},
        }
    ).encode()


NAN5 = [math.nan] * 5
NORM_CASES = [
    ("all-nan", lambda d: d.update(state={"q01": NAN5, "q99": NAN5}, actions={"q01": NAN5, "q99": NAN5}),
     "state.q01[0]: expected a finite number", "got nan"),
    ("inf", put("actions.q99", [1.0, 1.0, math.inf, 1.0, 1.0]), "actions.q99[2]: expected a finite",
     "got inf"),
    ("huge", put("state.q99", [1e30] * 5), "state.q99[0]: expected a finite number within +-1e+09", "1e+30"),
    ("crossed", put("state.q01", [2.0, -2.0, -3.0, -4.0, -5.0]), "state.q01[0]: expected <= q99[0] (1.0)"),
    ("bools", put("state.q01", [True] * 5), "state.q01: expected a list of 5 numbers"),
    ("short", put("state.q01", [0.0, 0.0]), "state.q01: expected 5 values, got 2"),
    ("mode", put("mode", "minmax"), "mode: expected one of ['mean_std', 'quantile']"),
    ("not-object", put("state", []), "state: expected an object"),
]  # fmt: skip


@pytest.mark.parametrize(("norm", "expected"), [pytest.param(c[1], c[2:], id=c[0]) for c in NORM_CASES])
def test_malformed_norm_stats_are_refused(saved, tmp_path, norm, expected):
    path = variant(saved, tmp_path, norm=_quantile(saved, norm))
    refused(path, "norm_stats.json", "norm stats", *expected)


@pytest.mark.parametrize(
    ("std", "expected"),
    [
        ([0.0, 1, 1, 1, 1], "state.std[0]: expected > 0, got 0.0"),
        ([1, 1, 1, -1.0, 1], "state.std[3]: expected > 0"),
    ],
)
def test_mean_std_needs_a_positive_std(saved, tmp_path, std, expected):
    refused(variant(saved, tmp_path, norm=_mean_std(std)), "norm_stats.json", "norm stats", expected)


def test_nested_norm_stats_are_refused(saved, tmp_path):
    path = variant(saved, tmp_path, norm=b"[" * 50_000 + b"]" * 50_000)
    refused(path, "norm_stats.json", "nesting", "at most 32 deep")


# ---------------------------------------------------------------------------------------------
# model.safetensors


def _split(raw: bytes) -> tuple[dict, bytes]:
    n = int.from_bytes(raw[:8], "little")
    return json.loads(raw[8 : 8 + n]), raw[8 + n :]


def _join(header: Any, body: bytes) -> bytes:
    text = header if isinstance(header, bytes) else json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text + body


def _forged(saved: Path, edit: Callable[[dict, bytes], tuple[Any, bytes]]) -> bytes:
    header, body = _split((saved / "model.safetensors").read_bytes())
    return _join(*edit(header, body))


def _entry(name: str, **changes: Any) -> Callable[[dict, bytes], tuple[Any, bytes]]:
    def edit(header: dict, body: bytes) -> tuple[Any, bytes]:
        header[name].update(changes)
        return header, body

    return edit


def _nan_at(name: str, value: float) -> Callable[[dict, bytes], tuple[Any, bytes]]:
    def edit(header: dict, body: bytes) -> tuple[Any, bytes]:
        start = header[name]["data_offsets"][0]
        return header, body[:start] + struct.pack("<f", value) + body[start + 4 :]

    return edit


W1 = "interface.memory.0.w1"  # F32 [1, 4, 32, 128]
W1_BYTES = 4 * 4 * 32 * 128
WEIGHT_CASES = [
    ("tiny-file", lambda s: b"\x01\x00", "header", ("an 8-byte header length", "a 2-byte file")),
    ("length-huge", lambda s: struct.pack("<Q", 2**63) + b"{}", "header length", ("at most 16,777,216",)),
    ("length-past-end", lambda s: struct.pack("<Q", 4096) + b"{}      ", "header length", ("within the",)),
    ("length-0", lambda s: struct.pack("<Q", 0) + b"{}", "header length", ("2 to",)),
    ("not-json", lambda s: _join(b"{nope", b""), "header json", ("valid JSON",)),
    ("deep", lambda s: _join(b"[" * 5000 + b"]" * 5000, b""), "header nesting", ("at most 3 deep",)),
    ("a-list", lambda s: _join(b"[]", b""), "header", ("a JSON object", "got list")),
    ("metadata", lambda s: _forged(s, lambda h, b: ({**h, "__metadata__": {"a": 1}}, b)),
     "header __metadata__", ("an object of strings",)),
    ("dtype", lambda s: _forged(s, _entry(W1, dtype="Q7")), f"tensor {W1!r}", ("a dtype among",)),
    ("int-dtype", lambda s: _forged(s, _entry(W1, dtype="I32")), f"tensor {W1!r}",
     ("dtype torch.float32", "dtype I32")),
    ("shape-neg", lambda s: _forged(s, _entry(W1, shape=[-1, 4, 32, 128])), f"tensor {W1!r}",
     ("a shape of non-negative integers",)),
    ("shape-bytes", lambda s: _forged(s, _entry(W1, shape=[2, 4, 32, 128])), f"tensor {W1!r}",
     (f"{2 * W1_BYTES:,} bytes (F32 [2, 4, 32, 128])", f"got {W1_BYTES:,} bytes")),
    ("offsets-out", lambda s: _forged(s, _entry(W1, data_offsets=[0, 10**12])), f"tensor {W1!r}",
     ("data_offsets [start, end] within the",)),
    ("extra-key", lambda s: _forged(s, _entry(W1, note="x")), f"tensor {W1!r}",
     ("an object of dtype, shape and data_offsets",)),
    ("trailing", lambda s: (s / "model.safetensors").read_bytes() + b"\0" * 64, "body",
     ("(the tensors' total)",)),
    ("truncated", lambda s: (s / "model.safetensors").read_bytes()[:-64], None, ("data_offsets",)),
    ("missing-tensor", lambda s: _forged(s, lambda h, b: ({k: v for k, v in h.items() if k != W1}, b)),
     None, ("missing",)),
    ("nan-weight", lambda s: _forged(s, _nan_at("interface.memory.1.alpha", math.nan)),
     "tensor 'interface.memory.1.alpha'", ("finite values", "1 NaN or infinite value(s)")),
    ("inf-weight", lambda s: _forged(s, _nan_at("embed.weight", -math.inf)), "tensor 'embed.weight'",
     ("finite values",)),
]  # fmt: skip


@pytest.mark.parametrize(("make", "field", "expected"), [pytest.param(*c[1:], id=c[0]) for c in WEIGHT_CASES])
def test_malformed_weights_are_refused(saved, tmp_path, make, field, expected):
    path = variant(saved, tmp_path, weights=make(saved))
    with pytest.raises(CheckpointError) as err:
        checkpoint.load(path)
    e = err.value
    assert Path(e.path).name == "model.safetensors" and str(e).startswith(f"{e.path}: "), str(e)
    if field is not None:
        assert e.field == field, str(e)
    for part in expected:
        assert part in str(e), (part, str(e))


def _last_tensor(saved: Path) -> str:
    header, _ = _split((saved / "model.safetensors").read_bytes())
    header.pop("__metadata__", None)
    return max(header, key=lambda n: header[n]["data_offsets"][1])


def test_a_gap_between_tensors_is_refused(saved, tmp_path):
    """Entries must lie back to back: the last tensor moved 8 bytes on leaves a hole before it."""
    last = _last_tensor(saved)

    def edit(header: dict, body: bytes) -> tuple[dict, bytes]:
        start, stop = header[last]["data_offsets"]
        header[last]["data_offsets"] = [start + 8, stop + 8]
        return header, body[:start] + b"\0" * 8 + body[start:]

    path = variant(saved, tmp_path, weights=_forged(saved, edit))
    refused(path, "model.safetensors", f"tensor {last!r}", "back to back", "got byte")


def test_an_untouched_checkpoint_still_loads(saved, tmp_path):
    """The sweep's base: the copies load when nothing is damaged."""
    loaded = checkpoint.load(variant(saved, tmp_path, weights=(saved / "model.safetensors").read_bytes()))
    assert loaded.cfg == get_config("tiny") and isinstance(loaded.cfg, PolicyConfig)
    assert all(torch.isfinite(p).all() for p in loaded.parameters())


def test_the_finite_check_is_exact_when_the_sum_overflows(tmp_path):
    """Finite weights whose sum overflows pass (the exact test runs); one NaN among them does not."""
    big = torch.full((4,), 3e38)
    assert not torch.isfinite(big.sum())
    checkpoint_check.check_finite(tmp_path / "w", "big", big)
    big[2] = math.nan
    with pytest.raises(CheckpointError, match=r"tensor 'big': expected finite values, got 1 NaN or infinite"):
        checkpoint_check.check_finite(tmp_path / "w", "big", big)
