"""Hugging Face language models as the planner's sequence backbone (the optional extra ``hf``).

The paper plans with a VLA foundation model (Janus-1.5B; Qwen2.5-3B and LLaVA-7B in its
backbone ablation). Here the **decoder stack** of each model reads the planner's tokens through
``inputs_embeds``: our (B, N, D) context [V^, B^, T, E] and (B, L, D) waypoint queries are
projected from the token width ``D = config.dim`` to the model's hidden size, run through the
decoder with a **bidirectional** attention mask (padded context tokens masked out as keys), and
the hidden states at the query positions are projected back to ``D``.

Which submodule is used, per architecture (weights read with ``from_pretrained`` from a local
folder, ``local_files_only=True``: nothing is downloaded at run time):

``janus-1.5b``
    ``config.json`` of ``model_type`` ``janus`` (transformers' own Janus format, e.g. a
    checkpoint converted by transformers' ``convert_janus_weights_to_hf.py``; DeepSeek's original
    ``multi_modality`` repos are not this format). Loaded as
    :class:`transformers.JanusForConditionalGeneration`; its ``model.language_model`` (a Llama
    decoder) is kept. The SigLIP vision tower, aligners, the VQ image tokenizer, the generation
    heads and the LM head are dropped: images reach the planner as our
    :class:`~cmmi_bench.models.encoders.CameraEncoder` tokens, fused by AGOT and DCMT.
``qwen2.5-3b``
    ``model_type`` ``qwen2`` (e.g. ``Qwen/Qwen2.5-3B``), loaded as
    :class:`transformers.Qwen2ForCausalLM`; its ``model`` (the Qwen2 decoder) is kept, the LM head
    dropped.
``llava-7b``
    ``model_type`` ``llava`` (e.g. ``llava-hf/llava-1.5-7b-hf``), loaded as
    :class:`transformers.LlavaForConditionalGeneration`; its ``model.language_model`` (the
    Llama/Vicuna decoder) is kept, the CLIP vision tower, the multimodal projector and the LM
    head are dropped.

Each is loaded with the class its checkpoints are saved from, so transformers' own key renaming
for older checkpoint layouts applies; the parts not kept are freed once the decoder is taken.

Choices made here, on purpose: the model's token-embedding table is dropped (every input is an
embedding we compute: numeric waypoint tokens by value, text by our word-hash encoder, where
WAM-Flow adds 20,001 number tokens to the LLM's vocabulary); and the decoder attends
bidirectionally, like the ``tiny`` backbone, so every waypoint token's posterior conditions on
all of ``x_t``: the decoder's causal mask is replaced by our own 4-D mask (the decoders were
pretrained causally; fine-tuning adapts them).

Examples
--------
>>> ARCHITECTURES["qwen2.5-3b"].model_type
'qwen2'
>>> sorted(ARCHITECTURES)
['janus-1.5b', 'llava-7b', 'qwen2.5-3b']
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, cast

import torch
from torch import Tensor, nn

from cmmi_bench.core.errors import InputError, MissingExtra
from cmmi_bench.models.config import ModelConfig

#: ``ModelConfig.backbone_dtype`` values and the torch dtype each means.
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


@dataclass(frozen=True)
class HFArchitecture:
    """How one named backbone is loaded: the checkpoint's ``model_type``, the transformers class
    that reads it, and the dotted attribute path of the decoder inside that model."""

    name: str
    model_type: str
    model_class: str
    decoder_path: str


ARCHITECTURES: dict[str, HFArchitecture] = {
    a.name: a
    for a in (
        HFArchitecture("janus-1.5b", "janus", "JanusForConditionalGeneration", "model.language_model"),
        HFArchitecture("qwen2.5-3b", "qwen2", "Qwen2ForCausalLM", "model"),
        HFArchitecture("llava-7b", "llava", "LlavaForConditionalGeneration", "model.language_model"),
    )
}


class _HiddenSize(Protocol):
    hidden_size: int


class _DecoderOutput(Protocol):
    last_hidden_state: Tensor


class PretrainedDecoder(Protocol):
    """What :class:`HFBackbone` uses of a transformers decoder, typed here because transformers is
    imported at run time (mypy sees none of its types) and ``nn.Module`` types every attribute it
    does not know as a submodule or a tensor."""

    config: _HiddenSize

    def parameters(self, recurse: bool = True) -> Iterator[nn.Parameter]: ...

    def activation_checkpointing_enable(self, activation_checkpointing_kwargs: dict[str, Any]) -> None: ...

    def __call__(self, *, inputs_embeds: Tensor, attention_mask: Tensor, use_cache: bool) -> _DecoderOutput: ...


def import_transformers(what: str) -> Any:
    """The ``transformers`` module, or :class:`MissingExtra` naming the ``hf`` extra."""
    try:
        return importlib.import_module("transformers")
    except ImportError:
        raise MissingExtra("hf", "transformers", what) from None


@contextmanager
def _quiet(transformers: Any) -> Iterator[None]:
    """Silence transformers' loading bars and load report for the duration of a load."""
    logging = transformers.utils.logging
    level = logging.get_verbosity()
    bars = logging.is_progress_bar_enabled()
    logging.set_verbosity_error()
    logging.disable_progress_bar()
    try:
        yield
    finally:
        logging.set_verbosity(level)
        if bars:
            logging.enable_progress_bar()


def load_decoder(name: str, path: str | Path | None, dtype: str = "float32") -> nn.Module:
    """The decoder stack of backbone ``name`` with the pretrained weights in the folder ``path``.

    Parameters
    ----------
    name
        ``janus-1.5b``, ``qwen2.5-3b`` or ``llava-7b`` (:data:`ARCHITECTURES`).
    path
        A folder written by ``save_pretrained`` (``config.json`` + weights); read with
        ``local_files_only=True``.
    dtype
        ``float32``, ``bfloat16`` or ``float16``: the dtype the weights are loaded in.

    Returns
    -------
    The decoder module (``LlamaModel`` / ``Qwen2Model``) without its token-embedding table; call it
    with ``inputs_embeds`` (B, S, hidden) and a 4-D additive ``attention_mask``.

    Raises
    ------
    InputError
        ``path`` missing, not a folder, without ``config.json``, or of another ``model_type``.
    MissingExtra
        ``transformers`` is not installed.
    """
    arch = ARCHITECTURES[name]
    what = f"the backbone {name!r}"
    if path is None:
        raise InputError(
            None,
            "backbone_path",
            f"a local folder with the {name} weights in transformers format (--backbone-path); "
            "nothing is downloaded at run time",
        )
    folder = Path(path)
    if not folder.is_dir():
        raise InputError(
            folder,
            "backbone_path",
            f"an existing folder with the {name} weights (config.json + safetensors from save_pretrained)",
        )
    if not (folder / "config.json").is_file():
        raise InputError(
            folder / "config.json", None, f"the transformers config of {name} (a folder written by save_pretrained)"
        )
    transformers = import_transformers(what)
    with _quiet(transformers):
        try:
            hf_config = transformers.AutoConfig.from_pretrained(folder, local_files_only=True)
        except (OSError, ValueError) as exc:
            raise InputError(
                folder / "config.json",
                None,
                f"a transformers config of {name}",
                got=f"{type(exc).__name__}: {exc}"[:200],
            ) from None
        if hf_config.model_type != arch.model_type:
            raise InputError(
                folder / "config.json",
                "model_type",
                f"{arch.model_type!r} for the backbone {name}",
                got=repr(hf_config.model_type),
            )
        try:
            model = getattr(transformers, arch.model_class).from_pretrained(
                folder, local_files_only=True, dtype=DTYPES[dtype], attn_implementation="sdpa"
            )
        except OSError as exc:  # no weight files, or unreadable ones
            raise InputError(
                folder,
                None,
                f"the {name} weights (safetensors or a torch bin written by save_pretrained)",
                got=f"{type(exc).__name__}: {exc}"[:200],
            ) from None
    decoder = model
    for attribute in arch.decoder_path.split("."):
        decoder = getattr(decoder, attribute)
    # Every input is an embedding we compute, so the vocabulary table is dead weight (100-300 M
    # parameters for these models) in memory, the optimiser and every checkpoint.
    decoder.embed_tokens = None
    return cast(nn.Module, decoder)  # a transformers model (Any to mypy): LlamaModel / Qwen2Model


def bidirectional_mask(keep: Tensor, dtype: torch.dtype) -> Tensor:
    """(B, S) bool keep-mask -> (B, 1, S, S) additive mask: 0 where a key is kept, dtype-min where padded.

    Every position attends to every kept position (no causal triangle).

    Examples
    --------
    >>> mask = bidirectional_mask(torch.tensor([[True, False]]), torch.float32)
    >>> mask[0, 0, :, 1].tolist() == [torch.finfo(torch.float32).min] * 2
    True
    """
    blocked = torch.zeros(keep.shape, dtype=dtype, device=keep.device).masked_fill(~keep, torch.finfo(dtype).min)
    return blocked[:, None, None, :].expand(-1, 1, keep.shape[1], -1)


class HFBackbone(nn.Module):
    """A pretrained decoder over [context, queries] with projections ``D -> hidden -> D``.

    Same interface as :class:`~cmmi_bench.models.backbone.TinyTransformer`:
    ``forward(context (B, N, D), context_mask (B, N) bool, queries (B, L, D)) -> (B, L, D)``.
    The projections run in float32; the decoder in ``config.backbone_dtype``.
    """

    decoder: PretrainedDecoder

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        decoder = load_decoder(config.backbone, config.backbone_path, config.backbone_dtype)
        self.decoder = cast(PretrainedDecoder, decoder)
        hidden = int(self.decoder.config.hidden_size)
        self.project_in = nn.Linear(config.dim, hidden)
        self.project_out = nn.Linear(hidden, config.dim)
        self.norm = nn.LayerNorm(config.dim)

    @property
    def hidden_size(self) -> int:
        return self.project_in.out_features

    def enable_gradient_checkpointing(self) -> None:
        """Recompute each decoder layer's activations in the backward pass instead of keeping them
        (transformers' ``activation_checkpointing_enable``, non-reentrant): the decoder's activation
        memory drops from every layer's to about one layer's, for a second forward pass of it in
        the backward. It acts in train mode only; gradients are those without it."""
        # quiet: transformers warns that the decoder has no token embeddings to pass gradients to, which is by design
        # here
        with _quiet(import_transformers("gradient checkpointing")):
            self.decoder.activation_checkpointing_enable(activation_checkpointing_kwargs={"use_reentrant": False})

    def forward(self, context: Tensor, context_mask: Tensor, queries: Tensor) -> Tensor:
        dtype = next(self.decoder.parameters()).dtype
        x = self.project_in(torch.cat([context, queries], 1)).to(dtype)
        keep = torch.cat([context_mask, torch.ones(queries.shape[:2], dtype=torch.bool, device=queries.device)], 1)
        out = self.decoder(
            inputs_embeds=x, attention_mask=bidirectional_mask(keep, dtype), use_cache=False
        ).last_hidden_state
        planned: Tensor = self.norm(self.project_out(out[:, context.shape[1] :].to(queries.dtype)))
        return planned
