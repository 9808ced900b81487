"""Write a Hugging Face Llama/Qwen2-family causal LM, dense or pruned, as a GGUF file for llama.cpp.

Every size comes from the tensors, not from config fields, so a pruned model whose layers differ (attention
heads, KV heads, MLP width) exports as it is. A model whose layers all share one shape keeps its own GGUF
architecture (``llama`` or ``qwen2``). llama.cpp builds those with layer 0's sizes for every layer, so a model
whose layers differ is written as ``deci``: llama.cpp's Llama variant that reads head counts and MLP widths per
layer (from arrays), made for NVIDIA's Nemotron-NAS models. llama.cpp's ``qwen2`` also assumes
``heads * head_dim == hidden``, so a Qwen2 model with pruned heads is written as ``llama`` (or ``deci``): both
have optional Q/K/V biases and compute what Qwen2 computes. llama.cpp (like transformers) serves every KV head
of a layer to the same number of consecutive query heads; :mod:`bpf_prune` removes query heads evenly from
every KV group, so a layer's head counts are written as they are. The tensor-name mapping, the Q/K rope permutation
of the ``llama`` and ``deci`` architectures, the byte-level BPE tokenizer and the chat template are written
here, with the ``gguf`` package's ``GGUFWriter``; llama.cpp's conversion script is not needed.

The alignment pass (the paper's compilation pass) zero-pads every MLP to a multiple of 256 channels, the block
length of llama.cpp's k-quants: a tensor whose row length is not a multiple of it falls back to another quant
type. The padding is exact: the added channels have zero gate and up rows (``silu(0) * 0 = 0``) and zero down
columns. :attr:`ExportReport.kquant_fallbacks` names the tensors that would still fall back.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import gguf
import numpy as np
import torch

SUPPORTED_MODEL_TYPES = {"llama": "llama", "mistral": "llama", "qwen2": "qwen2"}
"""Hugging Face ``model_type`` -> GGUF architecture written for it when all layers share one shape."""

PER_LAYER_ARCH = "deci"
"""GGUF architecture written when layers differ in heads, KV heads or MLP width."""

_INTERLEAVED_ROPE = {"llama", PER_LAYER_ARCH}
"""Architectures whose RoPE rotates adjacent pairs (Hugging Face rotates halves: Q/K rows are permuted)."""

KQUANT_BLOCK = gguf.QK_K
"""Row length (input dimension) that llama.cpp's k-quants (Q4_K, Q5_K, Q6_K, ...) need a multiple of."""

LEGACY_BLOCK = gguf.GGML_QUANT_SIZES[gguf.GGMLQuantizationType.Q8_0][0]
"""Row length (32) that the fallback types (Q5_0, Q5_1, Q8_0, IQ4_NL) need a multiple of."""

KQUANT_FALLBACK = {"Q2_K": "IQ4_NL", "Q3_K": "IQ4_NL", "Q4_K": "Q5_0", "Q5_K": "Q5_1", "Q6_K": "Q8_0"}
"""What llama.cpp's quantizer stores instead of a k-quant when the row length is not a multiple of 256
(F16 when it is not a multiple of 32 either)."""

DTYPES = {"f16": (np.float16, gguf.LlamaFileType.MOSTLY_F16), "f32": (np.float32, gguf.LlamaFileType.ALL_F32)}
"""Weight types an export can write (norms and biases are always F32), with their GGUF file type."""

_LAYER_TENSORS = {
    "input_layernorm.weight": "attn_norm.weight",
    "self_attn.q_proj.weight": "attn_q.weight",
    "self_attn.q_proj.bias": "attn_q.bias",
    "self_attn.k_proj.weight": "attn_k.weight",
    "self_attn.k_proj.bias": "attn_k.bias",
    "self_attn.v_proj.weight": "attn_v.weight",
    "self_attn.v_proj.bias": "attn_v.bias",
    "self_attn.o_proj.weight": "attn_output.weight",
    "self_attn.o_proj.bias": "attn_output.bias",
    "post_attention_layernorm.weight": "ffn_norm.weight",
    "mlp.gate_proj.weight": "ffn_gate.weight",
    "mlp.up_proj.weight": "ffn_up.weight",
    "mlp.down_proj.weight": "ffn_down.weight",
}
"""Hugging Face tensor inside ``model.layers.N`` -> GGUF tensor inside ``blk.N``."""

_GLOBAL_TENSORS = {
    "model.embed_tokens.weight": "token_embd.weight",
    "model.norm.weight": "output_norm.weight",
    "lm_head.weight": "output.weight",
}
_REQUIRED_LAYER_TENSORS = [name for hf, name in _LAYER_TENSORS.items() if hf.endswith("weight")]
_LAYER_NAME = re.compile(r"model\.layers\.(\d+)\.(.+)")

# Byte-level BPE pre-tokenizers (tokenizer.json "pre_tokenizer") -> llama.cpp's name for the same splitting.
_GPT2_REGEX = "gpt2-regex"
_QWEN2_SPLIT = r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+"
_LLAMA3_SPLIT = _QWEN2_SPLIT.replace(r"\p{N}|", r"\p{N}{1,3}|")
_PRE_TOKENIZERS = {
    (("byte_level", _GPT2_REGEX),): "gpt-2",
    (("digits",), ("byte_level", _GPT2_REGEX)): "smollm",
    (("split", _QWEN2_SPLIT), ("byte_level", None)): "qwen2",
    (("split", _LLAMA3_SPLIT), ("byte_level", None)): "llama-bpe",
}
_PRE_TOKENIZER_NAMES = (
    "gpt-2 (ByteLevel), smollm (Digits + ByteLevel), qwen2 and llama-bpe (Split + ByteLevel)"
)


@dataclass(frozen=True)
class LayerShape:
    """Sizes of one decoder layer, read from its tensors."""

    n_head: int
    n_head_kv: int
    n_ff: int


@dataclass
class ExportReport:
    """What :func:`export_gguf` wrote."""

    path: Path
    arch: str
    dtype: str
    head_dim: int
    layers: list[LayerShape]
    tokenizer_pre: str
    n_params: int
    padded: dict[int, tuple[int, int]] = field(default_factory=dict)
    """Layer -> (MLP width before, after) for every layer the alignment pass padded."""
    kquant_fallbacks: dict[str, int] = field(default_factory=dict)
    """Tensor -> row length, for every matrix whose row length is not a multiple of 256 (no k-quant)."""

    def fallback_types(self, kquant: str = "Q5_K") -> dict[str, str]:
        """Tensor -> the type llama.cpp's quantizer stores instead of ``kquant`` (e.g. Q5_K -> Q5_1)."""
        if kquant not in KQUANT_FALLBACK:
            raise ValueError(f"unknown k-quant {kquant!r}; expected one of {sorted(KQUANT_FALLBACK)}")
        return {
            name: KQUANT_FALLBACK[kquant] if row % LEGACY_BLOCK == 0 else "F16"
            for name, row in self.kquant_fallbacks.items()
        }

    def summary(self) -> str:
        """A few human-readable lines: sizes, padding and k-quant fallbacks."""
        widths = sorted({layer.n_ff for layer in self.layers})
        heads = sorted({(layer.n_head, layer.n_head_kv) for layer in self.layers})
        lines = [
            f"{self.path}: GGUF {self.arch}, {self.n_params / 1e6:.1f} M params in {len(self.layers)} layers "
            f"written as {self.dtype}, tokenizer pre {self.tokenizer_pre}",
            f"  MLP widths {widths}; (heads, KV heads) {heads}; head_dim {self.head_dim}",
            f"  alignment padded {len(self.padded)} layers",
        ]
        if not self.kquant_fallbacks:
            lines.append("  every matrix takes k-quants")
        groups: dict[tuple[str, int, str], int] = {}
        for name, kind in self.fallback_types().items():
            key = (re.sub(r"^blk\.\d+\.", "", name), self.kquant_fallbacks[name], kind)
            groups[key] = groups.get(key, 0) + 1
        lines += [
            f"  no k-quant for {count} x {tensor} (row length {row} % 256 != 0): Q5_K -> {kind}"
            for (tensor, row, kind), count in sorted(groups.items())
        ]
        return "\n".join(lines)


def export_gguf(
    model, tokenizer, path: str | Path, *, dtype: str = "f16", align_mlp: int = KQUANT_BLOCK
) -> ExportReport:
    """Write ``model`` (a Llama/Mistral/Qwen2 ``*ForCausalLM``) and ``tokenizer`` to the GGUF file ``path``.

    ``dtype`` is the weight type (``f16`` or ``f32``). ``align_mlp`` zero-pads every MLP width up to a multiple
    of it (0 turns the pass off; layers already aligned are left alone). Raises ``ValueError`` naming what is
    supported when the model or tokenizer is not.
    """
    if dtype not in DTYPES:
        raise ValueError(f"dtype={dtype!r} is not supported; expected one of {sorted(DTYPES)}")
    if align_mlp < 0:
        raise ValueError(f"align_mlp={align_mlp} must be >= 0 (0 turns the alignment pass off)")
    config = model.config
    arch = gguf_arch(config)
    tensors, n_layers = _gguf_tensors(model)
    head_dim = _head_dim(config)
    layers = _layer_shapes(tensors, n_layers, head_dim)
    padded = pad_mlp(tensors, layers, align_mlp) if align_mlp else {}
    layers = _layer_shapes(tensors, n_layers, head_dim)
    vocab_size, hidden = tensors["token_embd.weight"].shape
    arch = _arch_for_shapes(arch, layers, head_dim, hidden)
    if arch in _INTERLEAVED_ROPE:
        _permute_qk(tensors, layers, head_dim)

    np_dtype, file_type = DTYPES[dtype]
    writer = gguf.GGUFWriter(str(path), arch)
    writer.add_name(Path(str(getattr(config, "_name_or_path", "") or "model")).name)
    writer.add_file_type(file_type)
    writer.add_quantization_version(gguf.GGML_QUANT_VERSION)
    writer.add_context_length(config.max_position_embeddings)
    writer.add_embedding_length(hidden)
    writer.add_block_count(n_layers)
    writer.add_feed_forward_length(_per_layer([layer.n_ff for layer in layers]))
    writer.add_head_count(_per_layer([layer.n_head for layer in layers]))
    writer.add_head_count_kv(_per_layer([layer.n_head_kv for layer in layers]))
    writer.add_key_length(head_dim)
    writer.add_value_length(head_dim)
    writer.add_rope_dimension_count(head_dim)
    writer.add_rope_freq_base(_rope_theta(config))
    writer.add_layer_norm_rms_eps(config.rms_norm_eps)
    writer.add_vocab_size(vocab_size)
    pre = _add_tokenizer(writer, tokenizer, vocab_size)
    for name, tensor in tensors.items():
        array = tensor.detach().to(torch.float32).cpu().numpy()
        writer.add_tensor(name, array.astype(np_dtype) if array.ndim == 2 else array)
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()

    return ExportReport(
        path=Path(path),
        arch=arch,
        dtype=dtype,
        head_dim=head_dim,
        layers=layers,
        tokenizer_pre=pre,
        n_params=sum(t.numel() for t in tensors.values()),
        padded=padded,
        kquant_fallbacks={
            name: t.shape[1] for name, t in tensors.items() if t.ndim == 2 and t.shape[1] % KQUANT_BLOCK
        },
    )


def layer_tensor_name(hf_name: str) -> str | None:
    """The GGUF name (``blk.N....``) of a Hugging Face decoder-layer tensor (``model.layers.N....``); ``None``
    for a tensor outside the decoder layers or without a GGUF counterpart."""
    match = _LAYER_NAME.fullmatch(hf_name)
    if match is None or match.group(2) not in _LAYER_TENSORS:
        return None
    return f"blk.{match.group(1)}.{_LAYER_TENSORS[match.group(2)]}"


def gguf_arch(config) -> str:
    """The GGUF architecture for a uniform model of this config; ``ValueError`` naming what is supported otherwise."""
    model_type = getattr(config, "model_type", None)
    if model_type not in SUPPORTED_MODEL_TYPES:
        raise ValueError(
            f"model_type {model_type!r} is not supported for GGUF export; supported: "
            f"{sorted(SUPPORTED_MODEL_TYPES)} (Llama, Mistral and Qwen2 families)"
        )
    if getattr(config, "hidden_act", "silu") != "silu":
        raise ValueError(
            f"hidden_act {config.hidden_act!r} is not supported; llama.cpp's {model_type} uses silu"
        )
    rope = getattr(config, "rope_parameters", None) or getattr(config, "rope_scaling", None) or {}
    rope_type = rope.get("rope_type", rope.get("type", "default"))
    if rope_type != "default":
        raise ValueError(f"rope_type {rope_type!r} is not supported; only 'default' (plain RoPE) is")
    window = getattr(config, "sliding_window", None)
    uses_window = getattr(config, "use_sliding_window", model_type == "mistral")
    if uses_window and window is not None and window < config.max_position_embeddings:
        raise ValueError(
            f"sliding_window={window} is not supported: the GGUF {SUPPORTED_MODEL_TYPES[model_type]} "
            "architecture attends to the whole context"
        )
    return SUPPORTED_MODEL_TYPES[model_type]


def _arch_for_shapes(native: str, layers: list[LayerShape], head_dim: int, hidden: int) -> str:
    """``native`` if llama.cpp's build of it can hold these layer shapes, else a Llama-family arch that can."""
    if len(set(layers)) > 1:
        return PER_LAYER_ARCH
    if native == "qwen2" and layers[0].n_head * head_dim != hidden:
        return "llama"
    return native


def pad_mlp(
    tensors: dict[str, torch.Tensor], layers: list[LayerShape], multiple: int
) -> dict[int, tuple[int, int]]:
    """Zero-pad, in place, each layer's MLP (GGUF-named ``tensors``) up to a width that is a multiple of ``multiple``.

    Exact: an added channel has zero gate and up rows and a zero down column, so it adds ``silu(0) * 0 = 0``.
    Layers already aligned are left alone. Returns {layer: (width before, width after)} for the padded layers.
    """
    padded = {}
    for index, layer in enumerate(layers):
        extra = -layer.n_ff % multiple
        if not extra:
            continue
        for part in ("ffn_gate", "ffn_up"):
            name = f"blk.{index}.{part}.weight"
            tensors[name] = torch.nn.functional.pad(tensors[name], (0, 0, 0, extra))
        name = f"blk.{index}.ffn_down.weight"
        tensors[name] = torch.nn.functional.pad(tensors[name], (0, extra))
        padded[index] = (layer.n_ff, layer.n_ff + extra)
    return padded


def _gguf_tensors(model) -> tuple[dict[str, torch.Tensor], int]:
    """The model's tensors under GGUF names (no ``output`` when tied to the embedding) and the layer count."""
    tied = model.get_output_embeddings().weight is model.get_input_embeddings().weight
    tensors: dict[str, torch.Tensor] = {}
    layer_ids = set()
    for hf_name, tensor in model.state_dict().items():
        if hf_name == "lm_head.weight" and tied:
            continue
        gguf_name = layer_tensor_name(hf_name)
        if gguf_name is not None:
            layer_ids.add(int(_LAYER_NAME.fullmatch(hf_name).group(1)))
            tensors[gguf_name] = tensor
        elif hf_name in _GLOBAL_TENSORS:
            tensors[_GLOBAL_TENSORS[hf_name]] = tensor
        elif not hf_name.endswith("rotary_emb.inv_freq"):
            raise ValueError(
                f"tensor {hf_name!r} has no GGUF counterpart; supported tensors: {sorted(_GLOBAL_TENSORS)} and "
                f"model.layers.N.{{{', '.join(_LAYER_TENSORS)}}}"
            )
    n_layers = len(layer_ids)
    if layer_ids != set(range(n_layers)):
        raise ValueError(f"decoder layers must be numbered 0..{n_layers - 1}; found {sorted(layer_ids)}")
    required = ["token_embd.weight", "output_norm.weight"] + (["output.weight"] if not tied else [])
    required += [f"blk.{i}.{name}" for i in range(n_layers) for name in _REQUIRED_LAYER_TENSORS]
    missing = [name for name in required if name not in tensors]
    if missing:
        raise ValueError(f"the model is missing tensors (GGUF names): {missing[:8]}")
    return tensors, n_layers


def _head_dim(config) -> int:
    head_dim = getattr(config, "head_dim", None) or config.hidden_size // config.num_attention_heads
    if head_dim % 2:
        raise ValueError(f"head_dim={head_dim} must be even for rotary embeddings")
    return head_dim


def _layer_shapes(tensors: dict[str, torch.Tensor], n_layers: int, head_dim: int) -> list[LayerShape]:
    """Per-layer sizes read from the tensors; ``ValueError`` naming the tensor when shapes disagree."""
    hidden = tensors["token_embd.weight"].shape[1]
    layers = []
    for i in range(n_layers):
        shape = {
            name: tuple(tensors[f"blk.{i}.{name}.weight"].shape)
            for name in ("attn_q", "attn_k", "attn_v", "attn_output", "ffn_gate", "ffn_up", "ffn_down")
        }
        q_rows, k_rows, n_ff = shape["attn_q"][0], shape["attn_k"][0], shape["ffn_gate"][0]
        expected = {
            "attn_q": (q_rows, hidden),
            "attn_k": (k_rows, hidden),
            "attn_v": (k_rows, hidden),
            "attn_output": (hidden, q_rows),
            "ffn_gate": (n_ff, hidden),
            "ffn_up": (n_ff, hidden),
            "ffn_down": (hidden, n_ff),
        }
        for name, want in expected.items():
            if shape[name] != want:
                raise ValueError(f"blk.{i}.{name}.weight has shape {shape[name]}, expected {want}")
        for name in ("attn_norm", "ffn_norm"):
            if tuple(tensors[f"blk.{i}.{name}.weight"].shape) != (hidden,):
                raise ValueError(f"blk.{i}.{name}.weight must have shape ({hidden},)")
        if q_rows % head_dim or k_rows % head_dim or not k_rows:
            raise ValueError(
                f"layer {i}: q rows {q_rows} and k rows {k_rows} must be positive multiples of head_dim={head_dim}"
            )
        n_head, n_head_kv = q_rows // head_dim, k_rows // head_dim
        if n_head % n_head_kv:
            raise ValueError(f"layer {i}: {n_head} attention heads is not a multiple of {n_head_kv} KV heads")
        layers.append(LayerShape(n_head=n_head, n_head_kv=n_head_kv, n_ff=n_ff))
    return layers


def _permute_qk(tensors: dict[str, torch.Tensor], layers: list[LayerShape], head_dim: int) -> None:
    """Reorder Q/K rows from Hugging Face's rotate-half RoPE to the adjacent pairs of llama.cpp's ``llama``/``deci``.

    Within each head, rows (first half, second half) become (pair 0, pair 1, ...): what llama.cpp's conversion
    script does for this architecture. Biases move with their rows.
    """
    for i, layer in enumerate(layers):
        for part, heads in (("attn_q", layer.n_head), ("attn_k", layer.n_head_kv)):
            for kind in ("weight", "bias"):
                name = f"blk.{i}.{part}.{kind}"
                if name in tensors:
                    t = tensors[name]
                    tensors[name] = (
                        t.reshape(heads, 2, head_dim // 2, *t.shape[1:]).transpose(1, 2).reshape(t.shape)
                    )


def _per_layer(values: list[int]) -> int | list[int]:
    return values[0] if len(set(values)) == 1 else values


def _rope_theta(config) -> float:
    rope = getattr(config, "rope_parameters", None) or {}
    return float(rope.get("rope_theta", getattr(config, "rope_theta", 10000.0)))


def _add_tokenizer(writer: gguf.GGUFWriter, tokenizer, vocab_size: int) -> str:
    """Write a byte-level BPE tokenizer, its special tokens and chat template; return llama.cpp's pre name."""
    backend = getattr(tokenizer, "backend_tokenizer", None)
    spec = json.loads(backend.to_str()) if backend is not None else {}
    model, decoder = spec.get("model") or {}, spec.get("decoder") or {}
    if model.get("type") != "BPE" or decoder.get("type") != "ByteLevel":
        raise ValueError(
            "only byte-level BPE tokenizers (gpt2-style: SmolLM2, Qwen2, Llama 3) can be exported; got "
            f"model {model.get('type')!r} with decoder {decoder.get('type')!r}"
        )
    normalizer = (spec.get("normalizer") or {}).get("type")
    if normalizer not in (None, "NFC"):
        raise ValueError(f"tokenizer normalizer {normalizer!r} is not supported (llama.cpp applies none)")
    pre = _pre_tokenizer_name(spec.get("pre_tokenizer"))

    vocab = tokenizer.get_vocab()
    if max(vocab.values()) >= vocab_size:
        raise ValueError(
            f"the tokenizer has token ids up to {max(vocab.values())} but the embedding only {vocab_size}"
        )
    tokens = [f"[PAD{i}]" for i in range(vocab_size)]
    types = [gguf.TokenType.UNUSED] * vocab_size
    for token, index in vocab.items():
        tokens[index], types[index] = token, gguf.TokenType.NORMAL
    for index, added in tokenizer.added_tokens_decoder.items():
        types[index] = gguf.TokenType.CONTROL if added.special else gguf.TokenType.USER_DEFINED
    merges = [m if isinstance(m, str) else " ".join(m) for m in model.get("merges", [])]

    writer.add_tokenizer_model("gpt2")
    writer.add_tokenizer_pre(pre)
    writer.add_token_list(tokens)
    writer.add_token_types(types)
    writer.add_token_merges(merges)
    for kind in ("bos", "eos", "unk", "pad"):
        token_id = getattr(tokenizer, f"{kind}_token_id", None)
        if token_id is not None:
            getattr(writer, f"add_{kind}_token_id")(token_id)
    plain = tokenizer.encode("a", add_special_tokens=False)
    full = tokenizer.encode("a", add_special_tokens=True)
    writer.add_add_bos_token(len(full) > len(plain) and full[0] == tokenizer.bos_token_id)
    writer.add_add_eos_token(len(full) > len(plain) and full[-1] == tokenizer.eos_token_id)
    writer.add_add_space_prefix(False)
    if isinstance(getattr(tokenizer, "chat_template", None), str):
        writer.add_chat_template(tokenizer.chat_template)
    return pre


def _pre_tokenizer_name(pre_tokenizer: dict | None) -> str:
    """llama.cpp's name for a tokenizer.json pre-tokenizer; ``ValueError`` listing the supported ones."""
    steps = (pre_tokenizer or {}).get("pretokenizers", [pre_tokenizer] if pre_tokenizer else [])
    fingerprint = []
    for step in steps:
        kind = step.get("type")
        if kind == "ByteLevel" and not step.get("add_prefix_space", False):
            fingerprint.append(("byte_level", _GPT2_REGEX if step.get("use_regex", True) else None))
        elif kind == "Digits" and step.get("individual_digits"):
            fingerprint.append(("digits",))
        elif kind == "Split" and step.get("behavior") == "Isolated" and not step.get("invert"):
            fingerprint.append(("split", (step.get("pattern") or {}).get("Regex")))
        else:
            fingerprint.append((kind, json.dumps(step, sort_keys=True)))
    name = _PRE_TOKENIZERS.get(tuple(fingerprint))
    if name is None:
        raise ValueError(
            f"pre-tokenizer {json.dumps(pre_tokenizer)[:200]} has no llama.cpp counterpart; supported: "
            f"{_PRE_TOKENIZER_NAMES}"
        )
    return name
