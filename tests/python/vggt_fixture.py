"""Build the VGGT-aggregator parity fixture from the official implementation.

The Rust teacher in ``trainer/src/vggt/`` reimplements the aggregator of
facebookresearch/vggt (DINOv2 ViT with registers as patch embedding, camera and
register tokens, alternating frame/global blocks with q/k norm, 2-D RoPE and
LayerScale) and SG-WAM's teacher pipeline around it (resize to 518x518 bicubic
with antialiasing, final aggregator layer, special tokens removed, adaptive
average pooling of the 37x37 grid to 8x8).  The official code is not on PyPI and
its repository is not fetched in CI, so this script runs once by hand and its
output is committed (tests/fixtures/vggt/, see the README there):

  OUT_DIR/model/config.json         our teacher config of the small architecture
  OUT_DIR/model/model.safetensors   random weights under the official names
                                    (``aggregator.*`` plus a small ``camera_head.*``
                                    that the teacher must ignore)
  OUT_DIR/inputs.safetensors        two uint8 RGB frames of different sizes
  OUT_DIR/reference.safetensors     the official outputs (see REFERENCE_NOTES)
  OUT_DIR/vggt_1b_parameters.json   names and shapes of the released 1B aggregator
  OUT_DIR/meta.json                 versions, commit, config, notes

Every parameter gets non-trivial random values (norm weights 1 + N(0, 0.2),
LayerScale gammas in [0.3, 1], tokens N(0, 0.5), matrices scaled by
1/sqrt(fan_in)), so a wrong norm, scale or token index shows up.

  python tests/python/vggt_fixture.py --official /tmp/vggt-official OUT_DIR

``--official`` is a checkout of github.com/facebookresearch/vggt (the directory
that holds the ``vggt`` package).  Only ``vggt.models.aggregator``,
``vggt.layers`` and ``vggt.heads.camera_head`` are imported.
"""

import argparse
import json
import math
import os
import subprocess
import sys
from functools import partial

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

# The small architecture: the 1B aggregator's structure at toy width and depth. The image
# size stays 518 so the 37x37 grid and its uneven 8x8 pooling windows are exercised.
SMALL = {
    "img_size": 518,
    "patch_size": 14,
    "embed_dim": 32,
    "depth": 2,
    "num_heads": 2,
    "mlp_ratio": 4.0,
    "num_register_tokens": 4,
    "qk_norm": True,
    "rope_freq": 100.0,
    "init_values": 0.01,
    "aa_order": ["frame", "global"],
    "aa_block_size": 1,
    "patch_embed": {"depth": 2, "num_heads": 2, "mlp_ratio": 4.0, "init_values": 1.0},
}
POOLED_GRID = 8
# (height, width) of the two input frames: one upsampled on both axes, one downsampled on
# its width (where antialiasing matters) and upsampled on its height.
FRAME_SIZES = [(96, 128), (40, 600)]
PREPROCESSED_ROWS = 8

REFERENCE_NOTES = {
    "features": "[2, 64, 2E] f32: each frame alone (B=2 sequences of S=1), final aggregator "
    "layer, patch tokens, adaptive_avg_pool2d to 8x8, tokens row-major",
    "sequence_features": "[2, 64, 2E] f32: both frames as ONE sequence (B=1, S=2): frame 1 "
    "takes the other-frame camera/register tokens and global attention spans both",
    "final_layer_frame0": "[42, 2E] f32: frame 0's final layer, first 5 + 37 tokens (the "
    "special tokens, then the first row of patches), before pooling",
    "preprocessed_rows": "[2, 3, 8, 518] f32: the first 8 rows of each preprocessed image",
    "features_bf16_autocast": "[2, 64, 2E] f32: like features, under "
    "torch.autocast('cpu', dtype=torch.bfloat16) as the VGGT README runs it",
}


def import_official(path):
    sys.path.insert(0, os.path.abspath(path))
    from vggt.heads.camera_head import CameraHead
    from vggt.layers import MemEffAttention, NestedTensorBlock
    from vggt.layers.vision_transformer import DinoVisionTransformer
    from vggt.models.aggregator import Aggregator

    return Aggregator, DinoVisionTransformer, NestedTensorBlock, MemEffAttention, CameraHead


def official_commit(path):
    """The checkout's commit, or its COMMIT file's. Only a repository rooted at `path` counts:
    a copy inside another repository (an ignored folder of this project, say) would report
    that repository's HEAD."""
    def git(*args):
        return subprocess.check_output(
            ["git", "-C", path, *args], stderr=subprocess.DEVNULL, text=True
        ).strip()

    try:
        if os.path.realpath(git("rev-parse", "--show-toplevel")) == os.path.realpath(path):
            return git("rev-parse", "HEAD")
    except (OSError, subprocess.CalledProcessError):
        pass
    marker = os.path.join(path, "COMMIT")
    return open(marker).read().strip() if os.path.exists(marker) else "unknown"


def build_small(official):
    """The official Aggregator at the small config, with a DINOv2 of the same small size.

    ``Aggregator.__build_patch_embed__`` only offers the fixed DINOv2 sizes (ViT-S/B/L/g), so
    the patch embedding is replaced by the official ``DinoVisionTransformer`` built exactly as
    that method builds it (MemEffAttention blocks, registers, bicubic-antialiased position
    interpolation, offset 0, no block chunks, LayerScale 1.0) at the small width and depth.
    """
    Aggregator, Dino, NestedBlock, MemEff, CameraHead = official
    c = SMALL
    aggregator = Aggregator(
        img_size=c["img_size"],
        patch_size=c["patch_size"],
        embed_dim=c["embed_dim"],
        depth=c["depth"],
        num_heads=c["num_heads"],
        mlp_ratio=c["mlp_ratio"],
        num_register_tokens=c["num_register_tokens"],
        patch_embed="conv",
        aa_order=c["aa_order"],
        aa_block_size=c["aa_block_size"],
        qk_norm=c["qk_norm"],
        rope_freq=c["rope_freq"],
        init_values=c["init_values"],
    )
    pe = c["patch_embed"]
    aggregator.patch_embed = Dino(
        img_size=c["img_size"],
        patch_size=c["patch_size"],
        embed_dim=c["embed_dim"],
        depth=pe["depth"],
        num_heads=pe["num_heads"],
        mlp_ratio=pe["mlp_ratio"],
        block_fn=partial(NestedBlock, attn_class=MemEff),
        num_register_tokens=c["num_register_tokens"],
        interpolate_antialias=True,
        interpolate_offset=0.0,
        block_chunks=0,
        init_values=pe["init_values"],
    )
    aggregator.patch_embed.mask_token.requires_grad_(False)
    camera_head = CameraHead(dim_in=2 * c["embed_dim"], trunk_depth=1, num_heads=2)
    return aggregator, camera_head


def randomize(module, generator):
    with torch.no_grad():
        for name, param in module.named_parameters():
            leaf = name.rsplit(".", 1)[-1]
            if leaf == "gamma":
                param.copy_(0.3 + 0.7 * torch.rand(param.shape, generator=generator))
            elif leaf == "bias":
                param.copy_(0.1 * torch.randn(param.shape, generator=generator))
            elif param.dim() == 1:  # LayerNorm weights (norm1/2, q/k_norm, final norm)
                param.copy_(1.0 + 0.2 * torch.randn(param.shape, generator=generator))
            elif "token" in leaf or leaf == "pos_embed":
                param.copy_(0.5 * torch.randn(param.shape, generator=generator))
            else:
                fan_in = math.prod(param.shape[1:])
                param.copy_(torch.randn(param.shape, generator=generator) / math.sqrt(fan_in))


def make_frame(height, width, seed):
    """A smooth scene with sharp edges and texture, deterministic."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    image = np.stack(
        [
            120 + 80 * np.sin(x / (0.11 * width + 1)) * np.cos(y / (0.17 * height + 1)),
            100 + 60 * np.cos((x + y) / (0.07 * (width + height) + 1)),
            90 + 0.5 * (x % 23) * (y % 17) / 4,
        ],
        axis=-1,
    )
    box = (slice(height // 4, height // 2), slice(width // 3, 2 * width // 3))
    image[box] = [230, 40, 40]
    image += rng.normal(0, 6, image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def preprocess(frame_hwc, size):
    """SG-WAM's teacher preprocessing: [0, 1], bicubic antialiased resize, clamped."""
    x = torch.from_numpy(frame_hwc).permute(2, 0, 1)[None].to(torch.float32) / 255.0
    x = F.interpolate(x, size=(size, size), mode="bicubic", align_corners=False, antialias=True)
    return x.clamp(0.0, 1.0)[0]


def pooled_patch_tokens(final_layer, patch_start, grid, pooled):
    """[B, S, P, 2E] final layer -> [B*S, pooled^2, 2E]."""
    b, s, _, d = final_layer.shape
    patches = final_layer[:, :, patch_start:].reshape(b * s, grid, grid, d)
    pooled_grid = F.adaptive_avg_pool2d(patches.permute(0, 3, 1, 2), pooled)
    return pooled_grid.flatten(2).transpose(1, 2).contiguous()


def run(aggregator, images):
    with torch.no_grad():
        layers, patch_start = aggregator(images)
    return layers[-1], patch_start


def names_of_1b(official):
    Aggregator = official[0]
    # Built on the meta device (no memory); DINOv2's drop-path schedule calls .item() on a
    # linspace, which must then live on the CPU.
    linspace = torch.linspace
    torch.linspace = lambda *a, **k: linspace(*a, **{**k, "device": "cpu"})
    try:
        with torch.device("meta"):
            model = Aggregator()  # the released VGGT-1B aggregator: VGGT passes only sizes
    finally:
        torch.linspace = linspace
    return {f"aggregator.{n}": list(p.shape) for n, p in model.state_dict().items()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--official", required=True, help="checkout of facebookresearch/vggt")
    parser.add_argument("out_dir")
    args = parser.parse_args()
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)

    official = import_official(args.official)
    generator = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    aggregator, camera_head = build_small(official)
    randomize(aggregator, generator)
    randomize(camera_head, generator)
    aggregator.eval()

    os.makedirs(os.path.join(args.out_dir, "model"), exist_ok=True)
    weights = {f"aggregator.{n}": t.contiguous() for n, t in aggregator.state_dict().items()}
    weights.update({f"camera_head.{n}": t.contiguous() for n, t in camera_head.state_dict().items()})
    save_file(weights, os.path.join(args.out_dir, "model", "model.safetensors"))
    config = dict(SMALL)
    config["description"] = "random-weight parity fixture of the VGGT aggregator (not VGGT-1B)"
    with open(os.path.join(args.out_dir, "model", "config.json"), "w") as f:
        json.dump(config, f, indent=2)
        f.write("\n")

    frames = [make_frame(h, w, seed) for seed, (h, w) in enumerate(FRAME_SIZES)]
    size = SMALL["img_size"]
    grid = size // SMALL["patch_size"]
    images = torch.stack([preprocess(f, size) for f in frames])  # [2, 3, 518, 518]

    singles, patch_start = run(aggregator, images[:, None])  # B=2, S=1
    sequence, _ = run(aggregator, images[None])  # B=1, S=2
    with torch.autocast("cpu", dtype=torch.bfloat16):
        singles_bf16, _ = run(aggregator, images[:, None])
    reference = {
        "features": pooled_patch_tokens(singles, patch_start, grid, POOLED_GRID),
        "sequence_features": pooled_patch_tokens(sequence, patch_start, grid, POOLED_GRID),
        "final_layer_frame0": singles[0, 0, : patch_start + grid].contiguous(),
        "preprocessed_rows": images[:, :, :PREPROCESSED_ROWS].contiguous(),
        "features_bf16_autocast": pooled_patch_tokens(
            singles_bf16.float(), patch_start, grid, POOLED_GRID
        ),
    }
    save_file(reference, os.path.join(args.out_dir, "reference.safetensors"))
    inputs = {f"frame{i}": torch.from_numpy(f) for i, f in enumerate(frames)}
    save_file(inputs, os.path.join(args.out_dir, "inputs.safetensors"))

    with open(os.path.join(args.out_dir, "vggt_1b_parameters.json"), "w") as f:
        shapes = names_of_1b(official)
        lines = [f"  {json.dumps(n)}: {json.dumps(shapes[n])}" for n in sorted(shapes)]
        f.write("{\n" + ",\n".join(lines) + "\n}\n")
    meta = {
        "official_repository": "https://github.com/facebookresearch/vggt",
        "official_commit": official_commit(args.official),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "patch_start_idx": patch_start,
        "pooled_grid": POOLED_GRID,
        "frame_sizes_hw": FRAME_SIZES,
        "reference": REFERENCE_NOTES,
        "parameters_small": sum(t.numel() for n, t in weights.items() if n.startswith("aggregator.")),
    }
    with open(os.path.join(args.out_dir, "meta.json"), "w") as f:
        json.dump(meta, f, indent=2)
        f.write("\n")
    print(json.dumps({"out": args.out_dir, "parameters_small": meta["parameters_small"]}))


if __name__ == "__main__":
    main()
