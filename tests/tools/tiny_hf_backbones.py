"""Tiny random-weight Hugging Face models of the planner backbones' architectures.

Each builder makes a model of the class its real checkpoints are saved from (transformers'
Janus, Qwen2, LLaVA) with a two-layer text decoder of hidden size :data:`HIDDEN` (and minimal
vision parts where the class needs them), so that our loader, training and CLI run on the real
transformers code paths without downloading weights. Used by ``tests/models/test_hf_backbone.py``
and the ``gpu-train`` benchmark (``bench/cases/gpu_train.py``).

"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import transformers
from torch import nn

HIDDEN = 48  # != the tiny preset's dim (32): the projections are exercised both ways
TEXT = dict(
    hidden_size=HIDDEN,
    intermediate_size=64,
    num_hidden_layers=2,
    num_attention_heads=2,
    num_key_value_heads=1,
    vocab_size=96,
    max_position_embeddings=256,
)


def janus() -> tuple[Any, nn.Module, str]:
    config = transformers.JanusConfig(
        text_config=dict(model_type="llama", **TEXT),
        vision_config=dict(
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=1,
            num_attention_heads=2,
            image_size=32,
            patch_size=16,
            num_image_tokens=4,
            projection_dim=HIDDEN,
        ),
        vq_config=dict(
            embed_dim=8,
            num_embeddings=16,
            base_channels=32,
            channel_multiplier=[1, 1],
            num_res_blocks=1,
            latent_channels=32,
            projection_dim=HIDDEN,
            num_patches=4,
            image_token_embed_dim=HIDDEN,
            num_hidden_layers=1,
            hidden_size=HIDDEN,
        ),
    )
    model = transformers.JanusForConditionalGeneration(config)
    return model, model.model.language_model, "LlamaModel"


def qwen2() -> tuple[Any, nn.Module, str]:
    model = transformers.Qwen2ForCausalLM(transformers.Qwen2Config(**TEXT))
    return model, model.model, "Qwen2Model"


def llava() -> tuple[Any, nn.Module, str]:
    config = transformers.LlavaConfig(
        text_config=dict(model_type="llama", **TEXT),
        vision_config=dict(
            model_type="clip_vision_model",
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=1,
            num_attention_heads=2,
            image_size=32,
            patch_size=16,
            projection_dim=32,
        ),
        image_seq_length=4,
    )
    model = transformers.LlavaForConditionalGeneration(config)
    return model, model.model.language_model, "LlamaModel"


#: backbone name (``ModelConfig.backbone``) -> builder: (the whole model, its decoder, the decoder's class name)
BUILDERS: dict[str, Callable[[], tuple[Any, nn.Module, str]]] = {
    "janus-1.5b": janus,
    "qwen2.5-3b": qwen2,
    "llava-7b": llava,
}


def save_tiny(name: str, folder: Path) -> str:
    """Build the tiny model of backbone ``name`` (torch's current random state) and
    ``save_pretrained`` it into ``folder``; the decoder's class name."""
    model, _, decoder_class = BUILDERS[name]()
    model.save_pretrained(folder)
    return decoder_class
