"""The tiny variant's offline tokenizer: a small byte-level BPE, built deterministically.

pi05's pre-processor writes the prompt ``"Task: <instruction>, State: 12 200 34 255;\\nAction: "``
and tokenises it with PaliGemma's tokenizer (gated on the hub, 257k ids). The tiny variant uses this
byte-level BPE instead: every byte has an id, so any instruction tokenises; merges are learnt on
prompt-shaped text so that state bins and common instruction words are one or two tokens; every id
is below :data:`VOCAB_SIZE` (< the tiny model's vocabulary). A copy ships as package data in
``eventvla/policy/assets/tiny_tokenizer`` and is copied into every tiny checkpoint.

Usage:
    path = shipped_tokenizer_dir()          # the committed copy
    build_tiny_tokenizer(out_dir)           # rebuilds the same files (tests check it)
"""

from __future__ import annotations

from pathlib import Path

from eventvla.errors import MissingInputError

VOCAB_SIZE = 512
SPECIAL_TOKENS = ("<pad>", "<bos>", "<eos>", "<unk>")
ASSET_DIR = Path(__file__).resolve().parent / "assets" / "tiny_tokenizer"

_INSTRUCTIONS = (
    "pick up the cube and place it on the plate",
    "pick the cube and place it on the plate while avoiding the obstacle",
    "place the object on the plate",
    "place the object on the moving plate",
    "move to the target", "grasp the red cube", "put it down", "avoid the hand",
)


def _corpus() -> list[str]:
    lines = []
    for k, instruction in enumerate(_INSTRUCTIONS):
        for start in range(-1, 256, 3):
            state = " ".join(str((start + 37 * i + k) % 257 - 1) for i in range(4))
            lines.append(f"Task: {instruction}, State: {state};\nAction: ")
    return lines


def build_tiny_tokenizer(out_dir: Path | str) -> Path:
    """Trains the byte-level BPE on a fixed corpus and saves it as a ``PreTrainedTokenizerFast``.

    Deterministic: the same files every time (single-threaded training over a fixed corpus).
    """
    import os

    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tk = Tokenizer(models.BPE(unk_token="<unk>"))
    tk.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tk.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=VOCAB_SIZE, special_tokens=list(SPECIAL_TOKENS),
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tk.train_from_iterator(_corpus(), trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tk, pad_token="<pad>", bos_token="<bos>",
                                   eos_token="<eos>", unk_token="<unk>")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fast.save_pretrained(out)
    return out


def shipped_tokenizer_dir() -> Path:
    """The committed tiny tokenizer (package data).

    Raises:
        MissingInputError: the package data is missing (an install without ``assets/``).
    """
    if not (ASSET_DIR / "tokenizer.json").is_file():
        raise MissingInputError(f"{ASSET_DIR}/tokenizer.json: missing; rebuild it with "
                                "`python -m eventvla.policy.tokenizer` (eventvla.policy.tokenizer.build_tiny_tokenizer)")
    return ASSET_DIR


if __name__ == "__main__":
    print(build_tiny_tokenizer(ASSET_DIR))
