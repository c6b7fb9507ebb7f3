"""The naive single-threaded Python pipeline fram-label mcap is compared with: read every message
of a recording with `mcap` + `mcap-ros2-support` (decoding each one), and decode, centre-crop and
resize (bilinear) every JPEG to the layout's training size with Pillow. Prints one JSON line.

  python peer.py RECORDING.mcap [SIZE]
"""
import io
import json
import sys
import time

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from PIL import Image


def run(path, size):
    t0 = time.perf_counter()
    messages = images = 0
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, _channel, _message, msg in reader.iter_decoded_messages():
            messages += 1
            if hasattr(msg, "format") and hasattr(msg, "data"):
                img = Image.open(io.BytesIO(bytes(msg.data))).convert("RGB")
                w, h = img.size
                side = min(w, h)
                x0, y0 = (w - side) // 2, (h - side) // 2
                img.crop((x0, y0, x0 + side, y0 + side)).resize((size, size), Image.BILINEAR)
                images += 1
    return time.perf_counter() - t0, messages, images


if __name__ == "__main__":
    size = int(sys.argv[2]) if len(sys.argv) > 2 else 224
    best = None
    for _ in range(3):
        secs, messages, images = run(sys.argv[1], size)
        best = secs if best is None else min(best, secs)
    print(json.dumps({"best_s": best, "messages": messages, "images": images}))
