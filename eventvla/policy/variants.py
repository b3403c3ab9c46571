"""The named policy variants: the sizes the adapter swaps into lerobot's pi05 before every build.

lerobot 0.6.1 knows only the stock pi05 sizes (``gemma_2b`` VLM + ``gemma_300m`` action expert,
SigLIP so400m, vocabulary 257152: 4.1 B parameters). The ``tiny`` variant keeps the architecture
and shrinks every width so that it trains on a CPU. A :class:`VariantSpec` is plain data: it is
written into every checkpoint's ``eventvla.json`` and read back from there, so a checkpoint is built
with the sizes it was saved with, whatever this table says later.

Usage:
    spec = get_variant("tiny")
    spec.to_dict(); VariantSpec.from_dict(d)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass(frozen=True)
class GemmaSizes:
    """One Gemma stack (lerobot's ``GemmaConfig`` fields).

    Constraints of lerobot's pi05: ``num_heads`` must be 8 (a reshape hard-codes it), and the VLM
    and the expert must share ``num_heads``, ``num_kv_heads`` and ``head_dim`` (their q/k/v are
    concatenated for the joint attention).
    """

    width: int
    depth: int
    mlp_dim: int
    num_heads: int = 8
    num_kv_heads: int = 1
    head_dim: int = 256


@dataclass(frozen=True)
class VisionSizes:
    """The SigLIP tower. Its projector maps ``hidden_size`` to the VLM width."""

    hidden_size: int
    intermediate_size: int
    num_hidden_layers: int
    num_attention_heads: int
    patch_size: int = 14


@dataclass(frozen=True)
class VariantSpec:
    """Every size the adapter must swap in before lerobot builds a PI05Policy.

    Attributes:
        name: ``tiny``, ``small``, ``pi05`` or ``pi05_shallow``.
        vlm: The PaliGemma language model (lerobot's ``paligemma_variant`` slot).
        expert: The action expert (lerobot's ``action_expert_variant`` slot).
        vision: The SigLIP vision tower.
        vocab_size: Token ids emitted by the variant's tokenizer must stay below this.
        stock: True when these are lerobot's own sizes (no swap needed).
    """

    name: str
    vlm: GemmaSizes
    expert: GemmaSizes
    vision: VisionSizes
    vocab_size: int
    stock: bool = False

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, raw: dict) -> VariantSpec:
        return cls(name=raw["name"], vlm=GemmaSizes(**raw["vlm"]), expert=GemmaSizes(**raw["expert"]),
                   vision=VisionSizes(**raw["vision"]), vocab_size=int(raw["vocab_size"]),
                   stock=bool(raw.get("stock", False)))

    def validate(self) -> None:
        """Raises ValueError when lerobot's pi05 cannot run with these sizes."""
        for label, g in (("vlm", self.vlm), ("expert", self.expert)):
            if g.num_heads != 8:
                raise ValueError(f"variant {self.name}: {label}.num_heads={g.num_heads}, lerobot's pi05 needs 8")
        shared = ("num_heads", "num_kv_heads", "head_dim")
        if any(getattr(self.vlm, k) != getattr(self.expert, k) for k in shared):
            raise ValueError(f"variant {self.name}: vlm and expert must share {shared}")
        if self.vision.hidden_size % self.vision.num_attention_heads:
            raise ValueError(f"variant {self.name}: vision hidden_size must divide by its heads")


VARIANTS: dict[str, VariantSpec] = {
    # Sizes from the stack notes: trains at 5-15 steps/s on 2 CPU cores and learns image-conditioned
    # reaching; ~0.4 M parameters.
    "tiny": VariantSpec(
        name="tiny",
        vlm=GemmaSizes(width=64, depth=2, mlp_dim=128, head_dim=8),
        expert=GemmaSizes(width=32, depth=2, mlp_dim=64, head_dim=8),
        vision=VisionSizes(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4),
        vocab_size=1024,
    ),
    # ``tiny`` with every width doubled (~1.1 M parameters): the next point of success against size.
    "small": VariantSpec(
        name="small",
        vlm=GemmaSizes(width=128, depth=2, mlp_dim=256, head_dim=16),
        expert=GemmaSizes(width=64, depth=2, mlp_dim=128, head_dim=16),
        vision=VisionSizes(hidden_size=128, intermediate_size=256, num_hidden_layers=2, num_attention_heads=4),
        vocab_size=1024,
    ),
    # ``small`` twice as deep, with twice its MLP and SigLIP widths (2.5 M parameters, 6.6x ``tiny``):
    # issue 38's capacity point, the VLM's room for both the scene read-out and the skill.
    "medium": VariantSpec(
        name="medium",
        vlm=GemmaSizes(width=128, depth=4, mlp_dim=512, head_dim=16),
        expert=GemmaSizes(width=64, depth=4, mlp_dim=256, head_dim=16),
        vision=VisionSizes(hidden_size=128, intermediate_size=512, num_hidden_layers=4, num_attention_heads=4),
        vocab_size=1024,
    ),
    # lerobot's stock pi05 (openpi gemma_2b / gemma_300m, SigLIP so400m/14, PaliGemma vocabulary).
    "pi05": VariantSpec(
        name="pi05",
        vlm=GemmaSizes(width=2048, depth=18, mlp_dim=16_384, head_dim=256),
        expert=GemmaSizes(width=1024, depth=18, mlp_dim=4096, head_dim=256),
        vision=VisionSizes(hidden_size=1152, intermediate_size=4304, num_hidden_layers=27, num_attention_heads=16),
        vocab_size=257_152,
        stock=True,
    ),
    # The stock widths, vocabulary and tokenizer length with 2 of the 18 gemma layers (VLM and expert) and
    # 3 of SigLIP's 27: every tensor shape of pi05, at a depth whose training and labelling stages finish
    # on 2 CPU cores (pipelines/fullsize_cpu.sh; 1.6 B parameters, 1.05 B of them the embedding and lm_head).
    "pi05_shallow": VariantSpec(
        name="pi05_shallow",
        vlm=GemmaSizes(width=2048, depth=2, mlp_dim=16_384, head_dim=256),
        expert=GemmaSizes(width=1024, depth=2, mlp_dim=4096, head_dim=256),
        vision=VisionSizes(hidden_size=1152, intermediate_size=4304, num_hidden_layers=3, num_attention_heads=16),
        vocab_size=257_152,
    ),
}


def get_variant(name: str) -> VariantSpec:
    """The spec of a named variant.

    Raises:
        ValueError: unknown name (the message lists the known ones).
    """
    if name not in VARIANTS:
        raise ValueError(f"unknown policy variant {name!r}; expected one of {sorted(VARIANTS)}")
    return VARIANTS[name]


# PolicyConfig fields that shape the weights or what they were trained on: a checkpoint built from a base
# (finetune init_from=...) keeps the base's, so a config naming others is refused, not silently ignored.
ARCHITECTURE_FIELDS = ("chunk_size", "image_size", "tokenizer_max_length", "use_relative_actions")


@dataclass(frozen=True)
class PolicyConfig:
    """The policy preset (config group ``conf/policy/<name>.yaml``): which variant and how it runs.

    Attributes:
        variant: ``tiny`` (random init, CPU-sized) or ``pi05`` (the real model).
        chunk_size: Actions per chunk H.
        image_size: Square resolution the policy resizes (with padding) its camera images to.
        num_inference_steps: Flow-matching Euler steps per chunk.
        tokenizer_max_length: Prompt length in tokens (prompts are padded/truncated to it).
        use_relative_actions: Train on actions relative to the state (gripper kept absolute).
        dtype: ``float32`` or ``bfloat16`` (the vision tower stays float32).
        device: ``auto`` (CUDA when available), ``cpu``, ``cuda``, ``cuda:1``, ...
        pretrained_dir: ``pi05`` only: a local lerobot pi05 checkpoint directory (config.json +
            model.safetensors, downloaded beforehand); empty builds random weights.
        tokenizer_dir: Local tokenizer directory; empty uses the shipped tiny tokenizer (``tiny``).
            ``pi05`` needs the PaliGemma tokenizer directory (downloaded beforehand).
        attention: The VLM's and the expert's attention kernel: ``eager`` (lerobot's own), ``sdpa``
            (``torch.nn.functional.scaled_dot_product_attention``, the same outputs within 1e-5 in
            float32) or ``auto`` (``sdpa`` in float32, ``eager`` in bfloat16); a runtime choice, not
            part of the architecture (``eventvla.policy.adapter.attention``).
    """

    variant: str = "tiny"
    chunk_size: int = 50
    image_size: int = 56
    num_inference_steps: int = 10
    tokenizer_max_length: int = 64
    use_relative_actions: bool = True
    dtype: str = "float32"
    device: str = "auto"
    pretrained_dir: str = ""
    tokenizer_dir: str = ""
    attention: str = "auto"
