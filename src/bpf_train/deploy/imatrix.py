"""An importance matrix (llama.cpp's ``imatrix``) of a model on the task's own text, computed in transformers.

For every linear layer of the decoder blocks, what llama.cpp's ``llama-imatrix`` collects: the sum over tokens of
each input column's squared activation (``in_sum2``) and the number of tokens (``counts``), here over the run's
training prompts (its module's env, training split) followed by the model's own greedy answers to them. The file
is llama.cpp's GGUF imatrix format (``general.type`` ``imatrix``; per weight ``<name>.in_sum2`` [1 x n] and
``<name>.counts`` [1 x 1], F32; ``imatrix.datasets``, ``imatrix.chunk_count``, ``imatrix.chunk_size``), under the
weights' GGUF names; like ``llama-imatrix`` by default it has no entry for the output matrix or the embedding.
llama.cpp's ``llama-quantize --imatrix`` reads it, and so does :func:`read_imatrix`, which gives the quantizer
(:func:`bpf_train.deploy.quantize.quantize`) what ``llama-quantize`` gives it: ``in_sum2 / counts`` per column.

The statistics are those of the model as trained, before the export's alignment pass; the padded MLP channels
carry no activation, so a padded ``ffn_down`` takes zero importance there (:func:`pad_to`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from bpf_prune.export import layer_tensor_name

SUMS, COUNTS = ".in_sum2", ".counts"


@torch.no_grad()
def collect(model, tokenizer, texts: list[str]) -> dict[str, tuple[np.ndarray, int]]:
    """GGUF weight name -> (sum over tokens of each input column's squared activation, token count), over
    ``texts`` (each run alone, so no padding token counts)."""
    stats: dict[str, list] = {}
    hooks = []
    for name, module in model.named_modules():
        gguf_name = layer_tensor_name(f"{name}.weight")
        if gguf_name is None or not isinstance(module, torch.nn.Linear):
            continue
        stats[gguf_name] = [np.zeros(module.in_features), 0]

        def hook(_module, inputs, _output, entry=stats[gguf_name]):
            x = inputs[0].reshape(-1, inputs[0].shape[-1]).double()
            entry[0] += (x * x).sum(0).cpu().numpy()
            entry[1] += x.shape[0]

        hooks.append(module.register_forward_hook(hook))
    if not hooks:
        raise ValueError("the model has no decoder-layer linear layers with GGUF names (model.layers.N....)")
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    try:
        for text in texts:
            ids = tokenizer(text, return_tensors="pt", add_special_tokens=False).input_ids.to(device)
            model(ids)
    finally:
        for handle in hooks:
            handle.remove()
        model.train(was_training)
    return {name: (sums, count) for name, (sums, count) in stats.items()}


def write_imatrix(path: str | Path, stats: dict[str, tuple[np.ndarray, int]], dataset: str) -> Path:
    """Write ``stats`` (of :func:`collect`) as a llama.cpp GGUF imatrix file; ``dataset`` names the text."""
    import gguf

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = gguf.GGUFWriter(str(path), arch="")  # an imatrix file has no architecture
    writer.add_type(gguf.GGUFType.IMATRIX)
    writer.add_array(gguf.Keys.IMatrix.DATASETS, [dataset])
    tokens = max(count for _, count in stats.values())
    writer.add_uint32(gguf.Keys.IMatrix.CHUNK_COUNT, 1)  # the texts are not cut into chunks: one of all tokens
    writer.add_uint32(gguf.Keys.IMatrix.CHUNK_SIZE, tokens)
    for name in sorted(stats):
        sums, count = stats[name]
        writer.add_tensor(name + SUMS, np.asarray(sums, dtype=np.float32).reshape(1, -1))
        writer.add_tensor(name + COUNTS, np.array([[count]], dtype=np.float32))
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()
    return path


def read_imatrix(path: str | Path) -> dict[str, np.ndarray]:
    """Weight name -> importance per input column (``in_sum2 / counts``), as ``llama-quantize`` reads a GGUF
    imatrix file; ``ValueError`` when the file is not one."""
    from gguf import GGUFReader

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"importance matrix {path} does not exist")
    try:
        reader = GGUFReader(path)
    except ValueError as error:  # the legacy .dat format, or no GGUF at all
        raise ValueError(f"{path} is not a GGUF imatrix file (llama-imatrix's default format)") from error
    tensors = {t.name: np.asarray(t.data, dtype=np.float32).reshape(-1) for t in reader.tensors}
    names = {n[: -len(SUMS)] for n in tensors if n.endswith(SUMS)}
    if not names or any(name + COUNTS not in tensors for name in names):
        raise ValueError(f"{path} is not a GGUF imatrix file: it needs <weight>{SUMS} and <weight>{COUNTS} tensors")
    importance = {}
    for name in sorted(names):
        count = float(tensors[name + COUNTS][0])
        if count <= 0:
            raise ValueError(f"{path}: {name} has no tokens (counts {count})")
        importance[name] = tensors[name + SUMS] / count
    return importance


def pad_to(
    importance: dict[str, np.ndarray], row_lengths: dict[str, int], padded: dict[int, tuple[int, int]]
) -> dict[str, np.ndarray]:
    """``importance`` for a GGUF file whose matrices have these row lengths and whose layers the alignment pass
    ``padded`` (layer -> MLP width before, after; :attr:`bpf_prune.export.ExportReport.padded`): a padded
    ``ffn_down`` takes zero importance on its zero columns. ``ValueError`` for an entry of another model."""
    out = {}
    for name, values in importance.items():
        width = len(values)
        layer = int(name.split(".")[1]) if name.startswith("blk.") and name.endswith(".ffn_down.weight") else None
        if layer in padded and width == padded[layer][0]:
            values = np.pad(values, (0, padded[layer][1] - width))
        if name not in row_lengths or len(values) != row_lengths[name]:
            raise ValueError(
                f"the importance matrix has {width} columns for {name}, the GGUF file "
                f"{row_lengths.get(name, 'no such matrix')}: it is another model's"
            )
        out[name] = values
    return out


def task_imatrix(run_dir: str | Path, output: str | Path, prompts: int = 32) -> Path:
    """The importance matrix of the run's final model on ``prompts`` of its training prompts (its module's env,
    training split, the run's seed) and the model's greedy answers to them, written to ``output``."""
    from bpf_train import data
    from bpf_train.evaluate import generate
    from bpf_train.run import load_final

    run_dir = Path(run_dir)
    config, model, tokenizer = load_final(run_dir)
    rows = data.rl_prompts(config.module, prompts, config.env_kwargs("train"), seed=config.seed)
    questions = [row["prompt"][0]["content"] for row in rows]
    answers = generate(model, tokenizer, questions, config.completion_tokens)
    texts = [
        tokenizer.apply_chat_template(
            [{"role": "user", "content": q}, {"role": "assistant", "content": a}], tokenize=False
        )
        for q, (a, _) in zip(questions, answers, strict=True)
    ]
    dataset = f"{run_dir.name}: {prompts} training prompts of the {config.module} env and the model's answers"
    return write_imatrix(output, collect(model, tokenizer, texts), dataset)
