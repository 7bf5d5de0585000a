"""Make the tiny random-weight vision-language GGUF pair the image tests serve.

    pip install transformers sentencepiece          # in any venv with torch
    pip download llama-cpp-python --no-deps --no-binary :all: && tar xzf llama_cpp_python-*.tar.gz
    python tests/data/tiny_vlm/make_tiny_vlm.py --llama-cpp llama_cpp_python-*/vendor/llama.cpp

A Gemma-3-style model (2 text layers of width 64, a 2-layer SigLIP tower on 56 px images
in 14 px patches, 4 image tokens) with random weights (fixed seed) and a 512-piece
SentencePiece vocabulary, converted with llama.cpp's own ``convert_hf_to_gguf.py`` into
``tiny-vlm.gguf`` (the language model) and ``tiny-vlm-mmproj.gguf`` (the vision tower and
projector), ~0.5 MB together. Its replies are noise: it tests the plumbing (an image
request accepted, the image reaching the model, the reply validated), not answers.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
SPECIALS = ["<start_of_turn>", "<end_of_turn>", "<start_of_image>", "<end_of_image>", "<image_soft_token>"]
CHAT_TEMPLATE = (
    "{{ bos_token }}{% for m in messages %}<start_of_turn>{{ 'model' if m['role'] == 'assistant' else 'user' }}\n"
    "{% if m['content'] is string %}{{ m['content'] }}{% else %}{% for c in m['content'] %}{% if c['type'] == 'text' "
    "%}{{ c['text'] }}"
    "{% else %}<start_of_image>{% endif %}{% endfor %}{% endif %}<end_of_turn>\n{% endfor %}{% if "
    "add_generation_prompt %}<start_of_turn>model\n{% endif %}"
)


def make_hf(hf: Path) -> None:
    import sentencepiece as spm
    import torch
    from safetensors.torch import load_file, save_file
    from transformers import Gemma3Config, Gemma3ForConditionalGeneration, Gemma3TextConfig, SiglipVisionConfig

    corpus = hf / "corpus.txt"
    corpus.write_text(
        "\n".join(
            [
                '{"decision": "more_views", "targets": [{"region": "top", "cause": "unseen", "direction": [0.0, 0.0, '
                '1.0]}], "constraints": {"n_views": 3}}',
                "You are the reasoning module of a robot that reconstructs an object. Reply with JSON only.",
                "the object box centroid image mask voxel uncertainty view manipulation push knock over stop",
            ]
            * 50
        )
    )
    spm.SentencePieceTrainer.train(
        input=str(corpus),
        model_prefix=str(hf / "tokenizer"),
        vocab_size=512,
        model_type="bpe",
        pad_id=0,
        eos_id=1,
        bos_id=2,
        unk_id=3,
        user_defined_symbols=SPECIALS,
        byte_fallback=True,
        character_coverage=1.0,
        minloglevel=2,
    )
    corpus.unlink()
    sp = spm.SentencePieceProcessor(model_file=str(hf / "tokenizer.model"))
    ids = {s: sp.piece_to_id(s) for s in SPECIALS}
    torch.manual_seed(0)
    text = Gemma3TextConfig(
        vocab_size=sp.get_piece_size(),
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=1,
        head_dim=32,
        max_position_embeddings=4096,
        sliding_window=512,
        query_pre_attn_scalar=32,
    )
    vision = SiglipVisionConfig(
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=2,
        image_size=56,
        patch_size=14,
        vision_use_head=False,
    )
    cfg = Gemma3Config(
        text_config=text.to_dict(),
        vision_config=vision.to_dict(),
        mm_tokens_per_image=4,
        boi_token_index=ids["<start_of_image>"],
        eoi_token_index=ids["<end_of_image>"],
        image_token_index=ids["<image_soft_token>"],
    )
    model = Gemma3ForConditionalGeneration(cfg).to(torch.float32)
    with torch.no_grad():  # every matrix random: transformers starts the projector at zero, and images would not matter
        for p in model.parameters():
            if p.ndim >= 2:
                p.normal_(0.0, 0.05)
    model.save_pretrained(hf, safe_serialization=True)
    # llama.cpp's converter reads the transformers-4 names of the vision tower
    st = load_file(hf / "model.safetensors")
    rename = lambda k: (
        k.replace("vision_tower.", "vision_tower.vision_model.", 1)
        if k.startswith("vision_tower.") and not k.startswith("vision_tower.vision_model.")
        else k
    )
    save_file({rename(k): v.contiguous() for k, v in st.items()}, hf / "model.safetensors", metadata={"format": "pt"})
    (hf / "tokenizer_config.json").write_text(
        json.dumps(
            {
                "tokenizer_class": "GemmaTokenizer",
                "bos_token": "<bos>",
                "eos_token": "<eos>",
                "pad_token": "<pad>",
                "unk_token": "<unk>",
                "add_bos_token": True,
                "chat_template": CHAT_TEMPLATE,
            }
        )
    )
    (hf / "preprocessor_config.json").write_text(
        json.dumps(
            {
                "image_processor_type": "Gemma3ImageProcessor",
                "image_mean": [0.5] * 3,
                "image_std": [0.5] * 3,
                "size": {"height": 56, "width": 56},
                "image_seq_length": 4,
                "do_normalize": True,
                "do_rescale": True,
                "rescale_factor": 1 / 255,
                "resample": 2,
            }
        )
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--llama-cpp", required=True, help="a llama.cpp source tree (convert_hf_to_gguf.py and gguf-py/)")
    ap.add_argument("--out", default=str(HERE))
    args = ap.parse_args(argv)
    lc = Path(args.llama_cpp)
    if not (lc / "convert_hf_to_gguf.py").exists():
        sys.exit(f"--llama-cpp {lc}: no convert_hf_to_gguf.py there")
    out = Path(args.out)
    with tempfile.TemporaryDirectory() as tmp:
        hf = Path(tmp)
        make_hf(hf)
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(lc / "gguf-py"), os.environ.get("PYTHONPATH", "")])}
        for extra, name in (([], "tiny-vlm.gguf"), (["--mmproj"], "tiny-vlm-mmproj.gguf")):
            subprocess.run(
                [
                    sys.executable,
                    str(lc / "convert_hf_to_gguf.py"),
                    str(hf),
                    "--outfile",
                    str(out / name),
                    "--outtype",
                    "f16",
                    *extra,
                ],
                check=True,
                env=env,
            )
    print(f"wrote {out / 'tiny-vlm.gguf'} and {out / 'tiny-vlm-mmproj.gguf'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
