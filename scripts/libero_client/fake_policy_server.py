#!/usr/bin/env python3
"""A stand-in PolicyService for smoke runs of libero_client.py without a trained checkpoint.

Answers every Infer with a fixed, harmless chunk (a slow downward motion, gripper open) and
can save the images it receives, to check by eye that the views arrive upright:

    python scripts/libero_client/fake_policy_server.py --listen 127.0.0.1:50061 --save-dir /tmp/seen
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import threading
import time
import zlib
import struct
from concurrent import futures

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import libero_client as lc  # noqa: E402


def _png(path: pathlib.Path, height: int, width: int, rgb: bytes) -> None:
    """Writes an 8-bit RGB PNG with the standard library only."""
    rows = b"".join(b"\x00" + rgb[y * width * 3 : (y + 1) * width * 3] for y in range(height))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--listen", default="127.0.0.1:50061")
    p.add_argument("--horizon", type=int, default=8)
    p.add_argument("--save-dir", help="save the first request's images (and every 10th) as PNG here")
    p.add_argument("--stub-cache")
    args = p.parse_args()

    import grpc

    pb2, pb2_grpc = lc.load_stubs(lc.DEFAULT_PROTO, args.stub_cache)
    lock = threading.Lock()
    stats = {"requests": 0, "latency_ms": []}
    save = pathlib.Path(args.save_dir) if args.save_dir else None
    if save:
        save.mkdir(parents=True, exist_ok=True)

    class Service(pb2_grpc.PolicyServiceServicer):
        def Infer(self, request, context):
            t0 = time.monotonic()
            with lock:
                n = stats["requests"]
                stats["requests"] += 1
            for i, img in enumerate(request.images):
                if len(img.rgb) != img.height * img.width * 3:
                    context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"images[{i}].rgb has {len(img.rgb)} bytes")
            if save is not None and n % 10 == 0:
                for i, img in enumerate(request.images):
                    _png(save / f"req{n:04d}_view{i}_{img.height}x{img.width}.png", img.height, img.width, img.rgb)
            print(
                f"Infer #{n}: {len(request.images)} views "
                + ", ".join(f"{im.height}x{im.width}" for im in request.images)
                + f", state {len(request.state)}, instruction {request.instruction!r}",
                flush=True,
            )
            row = [0.0, 0.0, -0.2, 0.0, 0.0, 0.0, -1.0]
            with lock:
                stats["latency_ms"].append(1000 * (time.monotonic() - t0))
            return pb2.InferResponse(horizon=args.horizon, action_dim=7, actions=row * args.horizon, batch_size=1)

        def GetPolicyInfo(self, request, context):
            with lock:
                lat = sorted(stats["latency_ms"]) or [0.0]
                n = stats["requests"]
            return pb2.GetPolicyInfoResponse(
                checkpoint="(fake_policy_server.py)", horizon=args.horizon, action_dim=7, views=2,
                requests=n, batches=n, latency_p50_ms=lat[len(lat) // 2],
                latency_p95_ms=lat[int(0.95 * (len(lat) - 1))], latency_max_ms=lat[-1], device="cpu",
            )

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    pb2_grpc.add_PolicyServiceServicer_to_server(Service(), server)
    if not server.add_insecure_port(args.listen):
        print(f"cannot listen on {args.listen}", file=sys.stderr)
        return 1
    server.start()
    print(f"fake PolicyService on {args.listen}", flush=True)
    try:
        server.wait_for_termination()
    except KeyboardInterrupt:
        server.stop(grace=None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
