"""The GPU's resize against the CPU's: the views a GPU run patchifies on the device
(`train.preprocess_on_device`) go through CUDA's float antialiased bicubic kernel in two
rounded passes (width, then height), where the host path runs the CPU's uint8 kernel. Prints
the largest difference in 0..255 levels and the share of values that differ, on rendered-like
images (hard edges) at the ladder's 128 -> 256 px.

    python3 bench/resize_parity.py
"""
import torch
import torch.nn.functional as F


def main():
    torch.manual_seed(0)
    y, x = torch.meshgrid(torch.arange(128), torch.arange(128), indexing="ij")
    edges = (((x // 3 + y // 5) % 2) * 250).to(torch.uint8)
    noise = torch.randint(0, 256, (8, 3, 128, 128), dtype=torch.uint8)
    images = torch.cat([edges.expand(8, 3, 128, 128), noise])
    cpu = F.interpolate(images, size=(256, 256), mode="bicubic", antialias=True, align_corners=False)
    gpu = images.cuda().float()
    gpu = F.interpolate(gpu, size=(128, 256), mode="bicubic", antialias=True, align_corners=False)
    gpu = gpu.round().clamp(0, 255)
    gpu = F.interpolate(gpu, size=(256, 256), mode="bicubic", antialias=True, align_corners=False)
    gpu = gpu.round().clamp(0, 255).cpu()
    diff = (cpu.float() - gpu).abs()
    print(f"resize parity on {torch.cuda.get_device_name()}: max |diff| {diff.max().item():.0f} levels, "
          f"{100 * (diff > 0).float().mean().item():.4f} % of values differ")


if __name__ == "__main__":
    main()
