"""Import openpi's PyTorch pi0.5 weights (``model.safetensors``) into a T2Mem checkpoint.

``t2mem-import --openpi DIR --config reference --out CKPT [--openpi-config NAME] [--tokenizer FILE]
[--asset-id ID]``

openpi's ``PI0Pytorch`` (pi05=True) stores, under ``paligemma_with_expert.``, a transformers
``PaliGemmaForConditionalGeneration`` (SigLIP vision tower, linear projector, Gemma language
model) and a ``GemmaForCausalLM`` action expert whose RMSNorms are adaptive (``.dense`` maps
of the flow-time condition), plus ``action_in_proj``, ``action_out_proj``, ``time_mlp_in`` and
``time_mlp_out`` at the top level. Every T2Mem tensor of the base model is mapped by name and
shape (``rules``); the memory interface and the proprio projection (T2Mem's additions; pi0.5
puts the state in the prompt) are initialized fresh by their own rules, so the gates start at
tanh(alpha) = 0.01. Loaded with ``memory="off"`` the checkpoint computes pi0.5 itself; with the
memory on, the interface's keys and the proprio token join the action expert's attention, which
moves the actions away from pi0.5's (measured: ``python -m t2mem.pi05_deviation``).

openpi's model config. Besides the weights, the import reads what openpi's ``Pi0Config`` says
about the computation (``read_openpi_config``): ``action_horizon`` (the config's horizon: the
action tokens attend to each other, so the count matters), ``action_dim`` (the padded action
dim), ``max_token_len`` (the prompt budget) and ``discrete_state_input`` (the normalized state
discretized into the prompt, ``t2mem.tokenizer.state_prompt``), and ``pi05`` (a pi0 config is
refused). openpi's converter writes ``DIR/config.json`` with the first two (and the Gemma
variants, checked against the sizes); the others come from ``--openpi-config NAME`` (the
training config the weights were made with: ``OPENPI_TRAIN_CONFIGS``) or from
``--max-token-len`` / ``--discrete-state-input``; a field that is missing everywhere, unknown,
or given two different values is refused by name. The flow-time sin/cos is computed in float64
and the Euler steps' flow times summed in float32, as openpi does (config
``time_embedding_dtype``, ``euler_taus``).

Where the two structures differ, the importer converts (nothing in the blocks was changed to
match):
  * the vision tower's separate q/k/v projections (weights and biases) are concatenated into
    T2Mem's fused ``qkv`` (rows q, k, v; heads in the same order);
  * the GeGLU's ``gate_proj`` and ``up_proj`` are concatenated into ``gate_up`` (gate rows first);
  * norms need no conversion: T2Mem's Gemma RMSNorm is ``rms_norm(x) * (1 + scale)`` like
    openpi's (``weight`` -> ``scale``), its adaptive norm is openpi's ``dense`` map split as
    (scale, shift, gate) in the same order, and the prompt embedding is scaled by sqrt(width)
    in T2Mem as in openpi's ``embed_prefix`` (image tokens unscaled).
Tensors openpi stores that T2Mem has no use for are named in ``UNUSED`` and skipped: the VLM's
final norm (the prefix yields keys and values only), both ``lm_head`` matrices (the VLM's is
tied to the token embedding: if the file dedups the pair to ``lm_head`` it is the embedding).
Any other unknown tensor, any missing one and any shape mismatch is refused, all of them listed
by name, before the model is allocated or anything is written (``OpenpiImportError``; the CLI
exits 2). A pi0 checkpoint (state_proj, action_time_mlp, non-adaptive expert norms, or
``"pi05": false`` in its config) is refused as such: T2Mem's expert conditions its norms on flow
time, pi0 does not.

Normalization stats: openpi's ``assets/<asset_id>/norm_stats.json`` (``{"norm_stats": {"state":
{mean, std, q01, q99}, "actions": {...}}}``) become T2Mem's ``norm_stats.json``, in quantile mode
when q01/q99 are present (pi0.5's choice) and mean_std otherwise; their lengths set the config's
``proprio_dim`` and ``action_dim``. The prompt tokenizer is PaliGemma's SentencePiece model
(``tokenizer.model`` in DIR, or ``--tokenizer``), copied into the checkpoint (config tokenizer
"gemma").
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open

from t2mem import checkpoint
from t2mem.config import PolicyConfig, get_config, names
from t2mem.initialization import initialize_module
from t2mem.normalize import NormStats, NormStatsError
from t2mem.policy import T2MemPolicy
from t2mem.tokenizer import TOKENIZER_FILE, SentencePieceTokenizer, TokenizerError

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
# openpi's pi0.5 training configs and what their Pi0Config sets beyond the converter's config.json
OPENPI_TRAIN_CONFIGS: dict[str, dict[str, int | bool]] = {
    "pi05_base": {"action_horizon": 50, "max_token_len": 200, "discrete_state_input": True},
    "pi05_libero": {"action_horizon": 10, "max_token_len": 200, "discrete_state_input": False},
    "pi05_droid": {"action_horizon": 15, "max_token_len": 200, "discrete_state_input": True},
    "pi05_aloha": {"action_horizon": 50, "max_token_len": 200, "discrete_state_input": True},
}
# Gemma variants openpi names: (width, depth, mlp_dim, num_heads, num_kv_heads, head_dim)
GEMMA_VARIANTS: dict[str, tuple[int, ...]] = {
    "dummy": (64, 4, 128, 8, 1, 16),
    "gemma_300m": (1024, 18, 4096, 8, 1, 256),
    "gemma_300m_lora": (1024, 18, 4096, 8, 1, 256),
    "gemma_2b": (2048, 18, 16_384, 8, 1, 256),
    "gemma_2b_lora": (2048, 18, 16_384, 8, 1, 256),
}
MAPPED_FIELDS = ("action_dim", "action_horizon", "max_token_len", "discrete_state_input")
CHECKED_FIELDS = ("pi05", "paligemma_variant", "action_expert_variant", "precision")
IGNORED_FIELDS = ("dtype", "pytorch_compile_mode")  # training / compilation settings
PREFIX = "paligemma_with_expert."
VISION = PREFIX + "paligemma.model.vision_tower.vision_model."
PROJECTOR = PREFIX + "paligemma.model.multi_modal_projector.linear."
LM = PREFIX + "paligemma.model.language_model."
EXPERT = PREFIX + "gemma_expert.model."
EMBED = LM + "embed_tokens.weight"
LM_HEAD = PREFIX + "paligemma.lm_head.weight"  # tied to EMBED
EXPERT_HEAD = PREFIX + "gemma_expert.lm_head.weight"
PI0_ONLY = ("state_proj.weight", "action_time_mlp_in.weight", "action_time_mlp_out.weight")
FRESH_PREFIXES = ("interface.", "state_proj.")  # T2Mem's additions, initialized by their own rules


class OpenpiImportError(Exception):
    """An openpi checkpoint that does not map onto the config. Lists every offending tensor:
    ``unmapped`` (in the file, unknown), ``missing`` (expected, absent), ``mis_shaped``
    ((name, expected shape, shape in the file)); ``problem`` for anything else."""

    def __init__(
        self,
        path: Path | str,
        *,
        unmapped: list[str] | None = None,
        missing: list[str] | None = None,
        mis_shaped: list[tuple[str, tuple[int, ...], tuple[int, ...]]] | None = None,
        problem: str = "",
    ):
        self.path = str(path)
        self.unmapped, self.missing, self.mis_shaped = unmapped or [], missing or [], mis_shaped or []
        self.problem = problem
        parts = [problem] if problem else []
        if self.unmapped:
            parts.append(f"{len(self.unmapped)} unmapped tensor(s): {', '.join(self.unmapped)}")
        if self.missing:
            parts.append(f"{len(self.missing)} missing tensor(s): {', '.join(self.missing)}")
        if self.mis_shaped:
            shown = ", ".join(f"{n} (expected {list(e)}, got {list(g)})" for n, e, g in self.mis_shaped)
            parts.append(f"{len(self.mis_shaped)} mis-shaped tensor(s): {shown}")
        super().__init__(f"{path}: " + "; ".join(parts))


@dataclass(frozen=True)
class Rule:
    """T2Mem tensor ``target`` = ``sources`` (openpi names) copied, or concatenated along dim 0."""

    target: str
    sources: tuple[str, ...]

    def source_shapes(self, shape: tuple[int, ...]) -> dict[str, tuple[int, ...]]:
        """The shape each source must have for a target of ``shape`` (equal split along dim 0)."""
        n = len(self.sources)
        if shape[0] % n:
            raise ValueError(f"{self.target}: dim 0 ({shape[0]}) does not split into {n} sources")
        return {s: (shape[0] // n, *shape[1:]) for s in self.sources}


def _linear(target: str, source: str, bias: bool = True) -> list[Rule]:
    rules = [Rule(f"{target}.weight", (f"{source}.weight",))]
    return rules + ([Rule(f"{target}.bias", (f"{source}.bias",))] if bias else [])


def _gemma_layer(target: str, source: str, adaptive: bool) -> list[Rule]:
    """One Gemma decoder layer (VLM: plain norms; expert: adaptive norms)."""
    a = source + "self_attn."
    rules = [Rule(f"{target}.attn.{p}.weight", (f"{a}{p}_proj.weight",)) for p in ("q", "k", "v", "o")]
    rules.append(
        Rule(f"{target}.mlp.gate_up.weight", (f"{source}mlp.gate_proj.weight", f"{source}mlp.up_proj.weight"))
    )
    rules.append(Rule(f"{target}.mlp.down.weight", (f"{source}mlp.down_proj.weight",)))
    for t2, op in (("pre_attn_norm", "input_layernorm"), ("pre_ffw_norm", "post_attention_layernorm")):
        if adaptive:
            rules += _linear(f"{target}.{t2}.modulation", f"{source}{op}.dense")
        else:
            rules.append(Rule(f"{target}.{t2}.scale", (f"{source}{op}.weight",)))
    return rules


def rules(cfg: PolicyConfig) -> list[Rule]:
    """Every base-model tensor of a T2Mem policy of ``cfg`` and where it comes from in openpi."""
    out = [
        *_linear("vision.patch", VISION + "embeddings.patch_embedding"),
        Rule("vision.pos", (VISION + "embeddings.position_embedding.weight",)),
    ]
    for i in range(cfg.vision.depth):
        s = f"{VISION}encoder.layers.{i}."
        t = f"vision.blocks.{i}"
        qkv = tuple(f"{s}self_attn.{p}_proj" for p in ("q", "k", "v"))
        out += [
            *_linear(f"{t}.norm1", s + "layer_norm1"),
            Rule(f"{t}.qkv.weight", tuple(q + ".weight" for q in qkv)),
            Rule(f"{t}.qkv.bias", tuple(q + ".bias" for q in qkv)),
            *_linear(f"{t}.proj", s + "self_attn.out_proj"),
            *_linear(f"{t}.norm2", s + "layer_norm2"),
            *_linear(f"{t}.fc1", s + "mlp.fc1"),
            *_linear(f"{t}.fc2", s + "mlp.fc2"),
        ]
    out += [*_linear("vision.norm", VISION + "post_layernorm"), *_linear("vision.head", PROJECTOR[:-1])]
    out.append(Rule("embed.weight", (EMBED,)))
    for i in range(cfg.vlm.depth):
        out += _gemma_layer(f"vlm.{i}", f"{LM}layers.{i}.", adaptive=False)
    for i in range(cfg.expert.depth):
        out += _gemma_layer(f"expert.{i}", f"{EXPERT}layers.{i}.", adaptive=True)
    out += _linear("final_norm.modulation", EXPERT + "norm.dense")
    for t2, op in (("action_in", "action_in_proj"), ("action_out", "action_out_proj")):
        out += _linear(t2, op)
    out += _linear("time_mlp_in", "time_mlp_in") + _linear("time_mlp_out", "time_mlp_out")
    return out


def unused(cfg: PolicyConfig) -> dict[str, tuple[int, ...]]:
    """openpi tensors T2Mem does not use (skipped by name and shape)."""
    return {
        LM + "norm.weight": (cfg.vlm.width,),
        LM_HEAD: (cfg.vocab_size, cfg.vlm.width),
        EXPERT_HEAD: (cfg.vocab_size, cfg.expert.width),
    }


@dataclass(frozen=True)
class ImportPlan:
    """A checked mapping: the rules, the embedding's source and what is skipped."""

    rules: tuple[Rule, ...]
    skipped: tuple[str, ...]
    fresh: tuple[str, ...]  # T2Mem tensors initialized fresh


def plan_import(
    layout: Mapping[str, tuple[int, ...]], cfg: PolicyConfig, path: Path | str = ""
) -> ImportPlan:
    """Check an openpi file's tensor names and shapes (``layout``: name -> shape) against ``cfg``.

    Builds the T2Mem model on the meta device (nothing allocated). Raises ``OpenpiImportError``
    listing every unmapped, missing and mis-shaped tensor.
    """
    if cfg.vlm_lora.enabled:
        raise OpenpiImportError(
            path, problem="config.vlm_lora: expected rank 0 (import the base model; a recipe attaches LoRA)"
        )
    model = T2MemPolicy(cfg, device="meta", tokenizer=_NoTokenizer(cfg.vocab_size))
    shapes = {n: tuple(p.shape) for n, p in model.named_parameters()}
    rs = rules(cfg)
    if {r.target for r in rs} | {n for n in shapes if n.startswith(FRESH_PREFIXES)} != set(shapes):
        raise AssertionError("import rules do not cover the model")  # a programming error
    layout = {n: tuple(s) for n, s in layout.items()}
    if EMBED not in layout and LM_HEAD in layout:  # safetensors kept the tied pair under lm_head
        rs = [Rule(r.target, (LM_HEAD,)) if r.sources == (EMBED,) else r for r in rs]
    expected: dict[str, tuple[int, ...]] = {}
    for r in rs:
        expected.update(r.source_shapes(shapes[r.target]))
    skip = {n: s for n, s in unused(cfg).items() if n not in expected}
    pi0 = [n for n in PI0_ONLY if n in layout]
    unmapped = sorted(n for n in layout if n not in expected and n not in skip)
    missing = sorted(n for n in expected if n not in layout)
    mis_shaped = sorted(
        (n, s, layout[n]) for n, s in {**expected, **skip}.items() if n in layout and layout[n] != s
    )
    if pi0 or unmapped or missing or mis_shaped:
        problem = (
            f"a pi0 checkpoint ({', '.join(pi0)}): T2Mem imports pi0.5 (adaptive expert norms on flow time)"
            if pi0
            else f"does not map onto config {cfg.name!r}"
        )
        raise OpenpiImportError(
            path, unmapped=unmapped, missing=missing, mis_shaped=mis_shaped, problem=problem
        )
    return ImportPlan(
        tuple(rs),
        tuple(sorted(n for n in skip if n in layout)),
        tuple(n for n in shapes if n.startswith(FRESH_PREFIXES)),
    )


class _NoTokenizer:
    """Stands in for the tokenizer when only shapes are built (meta device)."""

    pad_id = 0

    def __init__(self, vocab_size: int):
        self.vocab_size = vocab_size

    def encode(self, text: str) -> list[int]:  # pragma: no cover - never called
        raise TokenizerError("no tokenizer: a shape-only model")

    encode_text = encode


@dataclass(frozen=True)
class OpenpiConfig:
    """What of openpi's model config the import maps, and where each value came from."""

    action_dim: int
    action_horizon: int
    max_token_len: int
    discrete_state_input: bool
    sources: tuple[tuple[str, str], ...] = ()  # (field, "DIR/config.json" | "--openpi-config X" | flag)

    def describe(self) -> str:
        where = dict(self.sources)
        return ", ".join(f"{f} {getattr(self, f)} ({where.get(f, '?')})" for f in MAPPED_FIELDS)


def _variant_sizes(t) -> tuple[int, ...]:
    return (t.width, t.depth, t.mlp_dim, t.num_heads, t.num_kv_heads, t.head_dim)


def read_openpi_config(
    directory: Path | str,
    cfg: PolicyConfig,
    *,
    train_config: str | None = None,
    overrides: Mapping[str, int | bool] | None = None,
) -> OpenpiConfig:
    """openpi's model config of the checkpoint in ``directory``: ``config.json`` (openpi's
    converter writes it), completed by ``train_config`` (a name in ``OPENPI_TRAIN_CONFIGS``) and
    ``overrides`` (the CLI's flags). Checks ``pi05`` and the Gemma variants against ``cfg``.

    Raises ``OpenpiImportError`` naming the field: a missing or malformed config.json, an unknown
    field, a value of the wrong type, a pi0 config, a variant whose sizes are not ``cfg``'s, two
    sources that disagree, a mapped field that no source gives. Reads JSON only.
    """
    path = Path(directory) / CONFIG_FILE
    if not path.is_file():
        raise OpenpiImportError(
            path, problem="expected openpi's config.json (its converter writes it), got none"
        )
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise OpenpiImportError(path, problem=f"expected JSON, got a parse error ({err})") from None
    if not isinstance(doc, dict):
        raise OpenpiImportError(path, problem=f"expected a JSON object, got {type(doc).__name__}")
    if doc.get("format") == checkpoint.FORMAT:
        raise OpenpiImportError(
            path, problem="a T2Mem checkpoint, not openpi's: load it with t2mem.checkpoint"
        )
    known = set(MAPPED_FIELDS + CHECKED_FIELDS + IGNORED_FIELDS)
    unknown = sorted(str(k) for k in set(doc) - known)
    if unknown:
        raise OpenpiImportError(
            path, problem=f"field {unknown[0]!r}: expected one of openpi's Pi0Config fields {sorted(known)}"
        )
    kinds = {"action_dim": int, "action_horizon": int, "max_token_len": int, "discrete_state_input": bool}
    for name, kind in (*kinds.items(), ("pi05", bool)):
        value = doc.get(name)
        if value is not None and (not isinstance(value, kind) or (kind is int and isinstance(value, bool))):
            raise OpenpiImportError(path, problem=f"field {name!r}: expected {kind.__name__}, got {value!r}")
    if doc.get("pi05") is False:
        raise OpenpiImportError(
            path, problem="field 'pi05': expected true, got false (a pi0 checkpoint: T2Mem imports pi0.5)"
        )
    for name, stack in (("paligemma_variant", cfg.vlm), ("action_expert_variant", cfg.expert)):
        variant = doc.get(name)
        if variant is None:
            continue
        if variant not in GEMMA_VARIANTS:
            raise OpenpiImportError(
                path, problem=f"field {name!r}: expected one of {sorted(GEMMA_VARIANTS)}, got {variant!r}"
            )
        if GEMMA_VARIANTS[variant] != _variant_sizes(stack):
            raise OpenpiImportError(
                path,
                problem=f"field {name!r}: {variant} has (width, depth, mlp, heads, kv heads, head dim) "
                f"{GEMMA_VARIANTS[variant]}; expected config {cfg.name!r}'s {_variant_sizes(stack)}",
            )
    layers: list[tuple[str, Mapping[str, object]]] = [(str(path), doc)]
    if train_config is not None:
        if train_config not in OPENPI_TRAIN_CONFIGS:
            raise OpenpiImportError(
                path,
                problem=f"--openpi-config: expected one of {sorted(OPENPI_TRAIN_CONFIGS)}, "
                f"got {train_config!r}",
            )
        layers.append((f"--openpi-config {train_config}", OPENPI_TRAIN_CONFIGS[train_config]))
    if overrides:
        layers.append(("flag", overrides))
    values: dict[str, object] = {}
    sources: dict[str, str] = {}
    for where, layer in layers:
        for name in MAPPED_FIELDS:
            value = layer.get(name)
            if value is None:
                continue
            if name in values and values[name] != value:
                raise OpenpiImportError(
                    path,
                    problem=f"field {name!r}: {sources[name]} says {values[name]!r}, {where} says {value!r}",
                )
            values[name], sources[name] = value, where
    for name in MAPPED_FIELDS:
        if name not in values:
            names = ", ".join(sorted(OPENPI_TRAIN_CONFIGS))
            raise OpenpiImportError(
                path,
                problem=f"field {name!r}: not in config.json; name the training config with "
                f"--openpi-config ({names}) or pass --{name.replace('_', '-')}",
            )
    for name in ("action_dim", "action_horizon", "max_token_len"):
        if int(values[name]) < 1:
            raise OpenpiImportError(path, problem=f"field {name!r}: expected >= 1, got {values[name]!r}")
    return OpenpiConfig(
        int(values["action_dim"]),
        int(values["action_horizon"]),
        int(values["max_token_len"]),
        bool(values["discrete_state_input"]),
        tuple(sources.items()),
    )


def apply_openpi_config(cfg: PolicyConfig, oc: OpenpiConfig) -> PolicyConfig:
    """``cfg`` with openpi's horizon, padded action dim, prompt budget and state format, the
    float64 flow-time embedding and the float32-summed Euler times openpi computes."""
    return replace(
        cfg,
        horizon=oc.action_horizon,
        action_pad_dim=oc.action_dim,
        action_dim=min(cfg.action_dim, oc.action_dim),
        max_prompt_tokens=oc.max_token_len,
        state_in_prompt=oc.discrete_state_input,
        time_embedding_dtype="float64",
        euler_taus="float32_sum",
    )


def read_layout(path: Path) -> dict[str, tuple[int, ...]]:
    """Tensor names and shapes of a safetensors file (header only)."""
    if not path.is_file():
        raise OpenpiImportError(path, problem=f"expected openpi's {WEIGHTS_FILE}, got no such file")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            return {n: tuple(f.get_slice(n).get_shape()) for n in f.keys()}
    except SafetensorError as err:
        raise OpenpiImportError(path, problem=f"expected a readable safetensors file ({err})") from None


def convert_norm_stats(doc: object, path: Path | str, mode: str | None = None) -> tuple[NormStats, str]:
    """openpi's norm_stats.json document -> (NormStats, mode used). Raises ``OpenpiImportError``."""
    inner = doc.get("norm_stats") if isinstance(doc, dict) else None
    if not isinstance(inner, dict) or not all(isinstance(inner.get(k), dict) for k in ("state", "actions")):
        raise OpenpiImportError(
            path, problem='norm stats: expected {"norm_stats": {"state": {...}, "actions": {...}}}'
        )
    fields = {
        k: {q: inner[k][q] for q in ("mean", "std", "q01", "q99") if inner[k].get(q) is not None}
        for k in ("state", "actions")
    }
    has_q = all("q01" in f and "q99" in f for f in fields.values())
    mode = mode or ("quantile" if has_q else "mean_std")
    try:
        dims = {k: len(next(iter(f.values()), [])) for k, f in fields.items()}
        stats = NormStats.from_dict({"mode": mode, **fields}, dims["state"], dims["actions"])
    except (NormStatsError, TypeError) as err:
        raise OpenpiImportError(path, problem=f"norm stats: {err}") from None
    return stats, mode


def find_norm_stats(directory: Path, asset_id: str | None) -> Path | None:
    """openpi's ``assets/<asset_id>/norm_stats.json`` in ``directory`` (None when there is none)."""
    if asset_id is not None:
        p = directory / "assets" / asset_id / "norm_stats.json"
        if not p.is_file():
            raise OpenpiImportError(p, problem=f"--asset-id {asset_id!r}: expected this file, got none")
        return p
    found = sorted(directory.glob("assets/*/norm_stats.json"))
    if len(found) > 1:
        ids = [p.parent.name for p in found]
        raise OpenpiImportError(
            directory, problem=f"several norm stats (asset ids {ids}): choose one with --asset-id"
        )
    return found[0] if found else None


@dataclass
class Imported:
    policy: T2MemPolicy
    plan: ImportPlan
    norm_stats_from: Path | None
    norm_mode: str | None
    openpi_config: OpenpiConfig


def import_openpi(
    directory: str | Path,
    cfg: PolicyConfig,
    *,
    tokenizer: str | Path | None = None,
    asset_id: str | None = None,
    norm_mode: str | None = None,
    seed: int = 0,
    train_config: str | None = None,
    overrides: Mapping[str, int | bool] | None = None,
    memory: str = "on",
) -> Imported:
    """Build a T2Mem policy (FP32, CPU, eval mode) from an openpi pi0.5 PyTorch checkpoint.

    Reads openpi's config (``read_openpi_config``: ``train_config`` and ``overrides`` complete
    it) and checks every name and shape (``plan_import``) first; then copies the mapped tensors
    and initializes the memory interface and proprio projection fresh from ``seed``. Memory: one
    FP32 copy of the model plus one source tensor at a time. ``memory`` is the returned policy's
    mode ("off": pi0.5).
    """
    root = Path(directory)
    if not root.is_dir():
        raise OpenpiImportError(root, problem="expected an openpi checkpoint directory, got none")
    if not (root / WEIGHTS_FILE).is_file():
        raise OpenpiImportError(
            root / WEIGHTS_FILE, problem=f"expected openpi's {WEIGHTS_FILE}, got no such file"
        )
    oc = read_openpi_config(root, cfg, train_config=train_config, overrides=overrides)
    cfg = apply_openpi_config(cfg, oc)
    tok_path = Path(tokenizer) if tokenizer is not None else root / TOKENIZER_FILE
    try:
        tok = SentencePieceTokenizer.from_file(tok_path)
    except TokenizerError as err:
        raise OpenpiImportError(
            tok_path, problem=f"tokenizer: {err} (PaliGemma's SentencePiece model; pass --tokenizer FILE)"
        ) from None
    stats_path = find_norm_stats(root, asset_id)
    stats, mode = (None, None)
    if stats_path is not None:
        stats, mode = convert_norm_stats(json.loads(stats_path.read_text()), stats_path, norm_mode)
        proprio_dim = len(stats.state.mean or stats.state.q01)
        action_dim = len(stats.actions.mean or stats.actions.q01)
        if action_dim > cfg.action_pad_dim:
            raise OpenpiImportError(
                stats_path,
                problem=f"norm stats: {action_dim} action values, more than the model's action_dim "
                f"{cfg.action_pad_dim} (config.json)",
            )
        cfg = replace(
            cfg,
            proprio_dim=proprio_dim,
            state_pad_dim=max(cfg.state_pad_dim, proprio_dim),
            action_dim=action_dim,
        )
    cfg = replace(cfg, tokenizer="gemma")
    if tok.vocab_size > cfg.vocab_size:
        raise OpenpiImportError(
            tok_path, problem=f"tokenizer: {tok.vocab_size} pieces, more than vocab_size {cfg.vocab_size}"
        )
    path = root / WEIGHTS_FILE
    plan = plan_import(read_layout(path), cfg, path)
    policy = T2MemPolicy(cfg, device="meta", norm_stats=stats, tokenizer=tok, memory=memory)
    policy = policy.to_empty(device="cpu")
    params = dict(policy.named_parameters())
    with torch.no_grad(), safe_open(str(path), framework="pt", device="cpu") as f:
        for r in plan.rules:
            parts = [f.get_tensor(s).to(torch.float32) for s in r.sources]
            params[r.target].copy_(parts[0] if len(parts) == 1 else torch.cat(parts, dim=0))
    gen = torch.Generator().manual_seed(seed)
    initialize_module(policy.interface, gen)
    initialize_module(policy.state_proj, gen)
    return Imported(policy.eval(), plan, stats_path, mode, oc)


def _config_arg(value: str) -> PolicyConfig:
    if value in names():
        return get_config(value)
    p = Path(value)
    if p.suffix == ".json" and p.is_file():
        return PolicyConfig.from_dict(json.loads(p.read_text()))
    raise argparse.ArgumentTypeError(f"expected one of {list(names())} or a config .json file, got {value!r}")


def main(argv: list[str] | None = None) -> int:
    """``t2mem-import``: an openpi pi0.5 PyTorch checkpoint -> a T2Mem checkpoint."""
    parser = argparse.ArgumentParser(prog="t2mem-import", description=main.__doc__)
    parser.add_argument("--openpi", required=True, help="openpi checkpoint directory (model.safetensors)")
    parser.add_argument("--config", required=True, type=_config_arg, help="config name or config .json")
    parser.add_argument("--out", required=True, help="T2Mem checkpoint directory to create")
    parser.add_argument("--tokenizer", help="PaliGemma's SentencePiece model (default DIR/tokenizer.model)")
    parser.add_argument("--asset-id", help="which assets/<id>/norm_stats.json to take (if several)")
    parser.add_argument(
        "--norm-mode", choices=("quantile", "mean_std"), help="default quantile when q01/q99 exist"
    )
    parser.add_argument(
        "--openpi-config",
        choices=sorted(OPENPI_TRAIN_CONFIGS),
        help="openpi training config the weights come from (horizon, prompt budget, state format)",
    )
    parser.add_argument("--max-token-len", type=int, help="openpi's max_token_len (the prompt budget)")
    parser.add_argument(
        "--discrete-state-input",
        choices=("true", "false"),
        help="openpi's discrete_state_input: the discretized state in the prompt",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the fresh memory interface")
    parser.add_argument("--bf16", action="store_true", help="store weights in bfloat16 (W0, rho stay FP32)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing checkpoint")
    args = parser.parse_args(argv)
    out = Path(args.out)
    if (out / checkpoint.WEIGHTS_FILE).exists() and not args.force:
        parser.error(f"{out} already holds a checkpoint (use --force to overwrite)")
    overrides: dict[str, int | bool] = {}
    if args.max_token_len is not None:
        overrides["max_token_len"] = args.max_token_len
    if args.discrete_state_input is not None:
        overrides["discrete_state_input"] = args.discrete_state_input == "true"
    try:
        got = import_openpi(
            args.openpi,
            args.config,
            tokenizer=args.tokenizer,
            asset_id=args.asset_id,
            norm_mode=args.norm_mode,
            seed=args.seed,
            train_config=args.openpi_config,
            overrides=overrides,
        )
    except OpenpiImportError as err:
        print(f"t2mem-import: {err}", file=sys.stderr)
        return 2
    checkpoint.save(got.policy, out, weights_dtype=torch.bfloat16 if args.bf16 else torch.float32)
    fresh = sum(p.numel() for n, p in got.policy.named_parameters() if n.startswith(FRESH_PREFIXES))
    print(
        f"wrote {out} (config {got.policy.cfg.name!r}): {len(got.plan.rules)} tensors mapped, "
        f"{fresh:,} fresh parameters (memory interface, proprio projection)"
    )
    print(f"  openpi config: {got.openpi_config.describe()}")
    if got.plan.skipped:
        print(f"  skipped (unused by T2Mem): {', '.join(got.plan.skipped)}")
    if got.norm_stats_from is not None:
        print(f"  norm stats from {got.norm_stats_from} ({got.norm_mode})")
    else:
        print("  no openpi norm stats found: identity stats written")
    return 0


if __name__ == "__main__":
    sys.exit(main())
