#!/usr/bin/env python3
"""Loads a dataset written by `modar data export --to lerobot` with the real `lerobot`
library and checks what it reads against the episodes it came from.

    .lerobot-venv/bin/python scripts/check-lerobot-export.py DATASET EXPECTED.json

EXPECTED.json (written by the caller): {"fps", "episodes": [{"frames", "task",
"state": [[...]] or null, "action": [[...]] or null, "mean_rgb": [[r, g, b], ...]}]}.
Prints one line per check; exits non-zero on the first failure.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np


def main():
    root, expected_path = Path(sys.argv[1]), Path(sys.argv[2])
    expected = json.loads(expected_path.read_text())
    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("modar/export", root=root)
    eps = expected["episodes"]
    assert ds.fps == expected["fps"], (ds.fps, expected["fps"])
    assert ds.num_episodes == len(eps), (ds.num_episodes, len(eps))
    assert ds.num_frames == sum(e["frames"] for e in eps), ds.num_frames
    print(f"lerobot {lerobot.__version__}: {ds.num_episodes} episodes, {ds.num_frames} frames at {ds.fps} fps, "
          f"features {sorted(ds.features)}")
    # the export's video as FFmpeg decodes it (what modar's importer reads), beside the
    # library's own decoder
    video = root / "videos/observation.images.rgb/chunk-000/file-000.mp4"
    ffmpeg_frames = None
    if video.exists():
        h, w, _ = ds.features["observation.images.rgb"]["shape"]
        raw = subprocess.run(["ffmpeg", "-v", "error", "-i", str(video), "-f", "rawvideo", "-pix_fmt", "rgb24", "-"],
                             capture_output=True, check=True).stdout
        ffmpeg_frames = np.frombuffer(raw, np.uint8).reshape(-1, h, w, 3)
        assert len(ffmpeg_frames) == ds.num_frames, (len(ffmpeg_frames), ds.num_frames)
    index = 0
    worst = 0.0
    decoders = 0.0
    for e, want in enumerate(eps):
        for t in range(want["frames"]):
            item = ds[index]
            assert int(item["episode_index"]) == e and int(item["frame_index"]) == t, (e, t)
            assert item["task"] == want["task"], (item["task"], want["task"])
            for key, name in [("observation.state", "state"), ("action", "action")]:
                if want[name] is not None:
                    got = item[key].numpy()
                    assert np.array_equal(got, np.array(want[name][t], dtype=np.float32)), (key, e, t, got)
            if want.get("mean_rgb"):
                img = item["observation.images.rgb"].numpy()  # [3, H, W] in [0, 1]
                mean = img.reshape(3, -1).mean(1) * 255
                worst = max(worst, float(np.abs(mean - np.array(want["mean_rgb"][t])).max()))
                theirs = img.transpose(1, 2, 0) * 255
                decoders = max(decoders, float(np.abs(theirs - ffmpeg_frames[index]).max()))
            index += 1
    print(f"every frame read back: states and actions exact, mean colour within {worst:.2f} levels of what "
          f"the first writer was given; the library's decoder and FFmpeg's within {decoders:.2f} levels per pixel")
    # each lossy encode at CRF 30 darkens these 64x48 gradients by about 2.5 levels: the
    # library's own, then modar's
    assert worst < 8.0, worst
    assert decoders <= 1.0, decoders


if __name__ == "__main__":
    main()
