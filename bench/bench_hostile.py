"""Peak memory of the node's image decode path: a normal camera image vs a decompression bomb, side by side.

Each case runs in a fresh Python process (peak RSS, ``ru_maxrss``, only ever
grows, so cases must not share one). A case imports the node's conversions,
builds a ``sensor_msgs/CompressedImage`` (a plain object with the same fields
when ROS is not importable), reads the peak RSS, then runs what the node's
image callback runs (``compressed_msg_to_rgb`` with the node's default
``image.max_pixels``, then ``resize_rgb`` to the default model input) and
reads the peak again. Cases:

- normal: a 640x480 RGB PNG of noise;
- bomb: a PNG declaring 16000x16000 RGB pixels of zeros (well under 1 MB
  on disk, 768 MB decoded), refused from its header (reason ``too_large``);
- unguarded (``--unguarded``): the same bomb given straight to
  ``cv2.imdecode``, i.e. what the decode costs without the header check.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_hostile [--unguarded] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import struct
import subprocess
import sys
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

BOMB_SIDE = 16000


def bomb_png(width: int = BOMB_SIDE, height: int = BOMB_SIDE) -> bytes:
    """A valid 8-bit RGB PNG of zeros, compressed row by row (never held decoded)."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    comp = zlib.compressobj(9)
    row = bytes(3 * width + 1)
    idat = b"".join(comp.compress(row) for _ in range(height)) + comp.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def run_case(name: str) -> dict:
    """One case in this process (called in a child); returns its figures."""
    import cv2
    import numpy as np

    from airloop_core.images import resize_rgb
    from airloop_ros.ros.image_messages import ImageDecodeError, compressed_msg_to_rgb
    from airloop_ros.settings import defaults

    p = defaults()
    if name == "normal":
        rng = np.random.default_rng(0)
        ok, buf = cv2.imencode(".png", rng.integers(0, 256, (480, 640, 3), dtype=np.uint8))
        data, fmt = buf.tobytes(), "png"
    else:
        data, fmt = bomb_png(), "png"
    try:
        from sensor_msgs.msg import CompressedImage
        msg = CompressedImage(format=fmt, data=data)
    except ImportError:
        from types import SimpleNamespace
        msg = SimpleNamespace(format=fmt, data=data)
    before = _peak_mib()
    outcome = "decoded"
    if name == "unguarded":
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
        outcome = f"decoded {img.shape[1]}x{img.shape[0]}" if img is not None else "cv2 refused"
    else:
        try:
            rgb = compressed_msg_to_rgb(msg, p["image.max_pixels"])
            resize_rgb(rgb, (p["model.input_height"], p["model.input_width"]))
            outcome = f"decoded {rgb.shape[1]}x{rgb.shape[0]}"
        except ImageDecodeError as exc:
            outcome = f"refused ({exc.reason})"
    after = _peak_mib()
    return {"case": name, "payload_bytes": len(data), "peak_before_mib": round(before, 1),
            "peak_after_mib": round(after, 1), "growth_mib": round(after - before, 1), "outcome": outcome}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_hostile", description=__doc__.split("\n")[0])
    ap.add_argument("--unguarded", action="store_true", help="also decode the bomb with cv2.imdecode directly")
    ap.add_argument("--json", help="write the rows here")
    ap.add_argument("--case", help=argparse.SUPPRESS)  # internal: run one case and print its row
    a = ap.parse_args(argv)
    if a.case:
        print(json.dumps(run_case(a.case)))
        return 0
    cases = ["normal", "bomb"] + (["unguarded"] if a.unguarded else [])
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    rows = []
    for name in cases:
        out = subprocess.run([sys.executable, "-m", "bench.bench_hostile", "--case", name], capture_output=True,
                             text=True, env=env, cwd=ROOT, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    normal = rows[0]["peak_after_mib"]
    print(f"{'case':<10} {'payload':>10} {'peak before':>12} {'peak after':>11} {'growth':>8} {'x normal':>9}  outcome")
    for r in rows:
        print(f"{r['case']:<10} {r['payload_bytes']:>10} {r['peak_before_mib']:>10.1f}Mi {r['peak_after_mib']:>9.1f}Mi "
              f"{r['growth_mib']:>6.1f}Mi {r['peak_after_mib'] / normal:>9.2f}  {r['outcome']}")
    if a.json:
        from bench.results import write_json  # not at the top: a case's process imports only what it measures

        write_json(a.json, rows, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
