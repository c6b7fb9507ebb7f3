"""Reads a fram-train run directory's TensorBoard event files with TensorBoard's own
EventAccumulator (the loader behind `tensorboard --logdir`, orphan purging included) and prints
what it sees as JSON: {"scalars": {tag: [[step, value], ...]}, "images": {tag: [[step, width,
height, decoded_width, decoded_height], ...]}, "files": [[[step, kind], ...], ...]}. The image
sizes are read twice: from the Summary.Image fields and by decoding the PNG with Pillow.
"files" lists each event file's events in order, as TensorBoard's record reader and Event proto
parse them: kind is "file_version:<v>", "summary", "session_log:<STATUS>" or "other".
Used by tests/train.rs.

Usage: python read_events.py RUN_DIR
"""
import glob
import io
import json
import os
import sys

from PIL import Image
from tensorboard.backend.event_processing import event_accumulator as ea
from tensorboard.backend.event_processing import event_file_loader
from tensorboard.compat.proto import event_pb2


def main(run_dir):
    acc = ea.EventAccumulator(run_dir, size_guidance={ea.SCALARS: 0, ea.IMAGES: 0})
    acc.Reload()
    tags = acc.Tags()
    out = {"scalars": {}, "images": {}}
    for tag in tags["scalars"]:
        out["scalars"][tag] = [[e.step, e.value] for e in acc.Scalars(tag)]
    for tag in tags["images"]:
        rows = []
        for e in acc.Images(tag):
            img = Image.open(io.BytesIO(e.encoded_image_string))
            img.load()
            rows.append([e.step, e.width, e.height, img.width, img.height])
        out["images"][tag] = rows
    out["files"] = []
    for path in sorted(glob.glob(os.path.join(run_dir, "*tfevents*"))):
        events = []
        for e in event_file_loader.RawEventFileLoader(path).Load():
            ev = event_pb2.Event.FromString(e)
            what = ev.WhichOneof("what")
            if what == "file_version":
                kind = "file_version:" + ev.file_version
            elif what == "session_log":
                kind = "session_log:" + event_pb2.SessionLog.SessionStatus.Name(ev.session_log.status)
            elif what == "summary":
                kind = "summary"
            else:
                kind = "other"
            events.append([ev.step, kind])
        out["files"].append(events)
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1])
