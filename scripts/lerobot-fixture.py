#!/usr/bin/env python3
"""Makes a small LeRobot dataset with the real `lerobot` library, for the importer's tests.

    .lerobot-venv/bin/python scripts/lerobot-fixture.py OUT [--episodes 2] [--frames 12]
        [--fps 10] [--vcodec libsvtav1] [--no-actions] [--depth]

--depth adds a depth camera, `observation.images.depth`, as a grey video at 1 cm per level
(import it with --depth-camera observation.images.depth --depth-scale 0.01).

Synthetic frames whose pixels encode (episode, frame) as smooth gradients (so a decoded
frame can be checked within codec tolerance), 6-D states and actions that are known
functions of (episode, frame), one task string per episode. Writes OUT (LeRobot's own
layout: meta/info.json, Parquet tables, one MP4 per camera) and OUT/expected.json: what was
written, for the Rust test to compare against after import.
"""

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

H, W = 48, 64
JOINTS = ["waist", "shoulder", "elbow", "wrist_pitch", "wrist_roll", "gripper"]


def image(ep, t, n):
    """A frame: red ramps with x, green with y, blue with time; offset per episode."""
    y, x = np.mgrid[0:H, 0:W]
    r = 40 + 160 * x / (W - 1)
    g = 40 + 160 * y / (H - 1)
    b = np.full((H, W), 30 + 180 * t / max(n - 1, 1))
    img = np.stack([r, g, b], -1) + 10 * ep
    return img.clip(0, 255).astype(np.uint8)


def depth_m(ep, t):
    """Depth in metres: 0.5 m at the top row to 1.0 m at the bottom, nearer each frame."""
    y, _ = np.mgrid[0:H, 0:W]
    return 0.5 + 0.5 * y / (H - 1) - 0.01 * t + 0.02 * ep


def depth(ep, t):
    """The depth camera as lerobot can store one: a grey 3-channel video, 1 cm per level
    (its image writer takes 3 channels only; 1-channel depth is a TODO in its code)."""
    grey = np.round(depth_m(ep, t) * 100).clip(0, 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=-1)


def state(ep, t):
    return np.array([0.1 * ep + 0.01 * t * (j + 1) for j in range(len(JOINTS))], dtype=np.float32)


def action(ep, t):
    return state(ep, t + 1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--fps", type=int, default=10)
    ap.add_argument("--vcodec", default="libsvtav1")
    ap.add_argument("--no-actions", action="store_true")
    ap.add_argument("--depth", action="store_true")
    args = ap.parse_args()

    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    features = {
        "observation.state": {"dtype": "float32", "shape": (len(JOINTS),), "names": JOINTS},
        "observation.images.top": {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
    }
    if not args.no_actions:
        features["action"] = {"dtype": "float32", "shape": (len(JOINTS),), "names": JOINTS}
    if args.depth:
        features["observation.images.depth"] = {
            "dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]}
    import inspect
    kwargs = {}
    if "vcodec" in inspect.signature(LeRobotDataset.create).parameters:
        kwargs["vcodec"] = args.vcodec
    elif args.vcodec != "libsvtav1":
        raise SystemExit(f"lerobot {lerobot.__version__} encodes with libsvtav1 only (--vcodec is 0.4's)")
    ds = LeRobotDataset.create(
        repo_id="modar/fixture", fps=args.fps, features=features, root=out, robot_type="synthetic_arm",
        use_videos=True, **kwargs)
    tasks = [f"move the arm, episode {ep}" for ep in range(args.episodes)]
    for ep in range(args.episodes):
        for t in range(args.frames):
            frame = {"observation.state": state(ep, t), "observation.images.top": image(ep, t, args.frames),
                     "task": tasks[ep]}
            if not args.no_actions:
                frame["action"] = action(ep, t)
            if args.depth:
                frame["observation.images.depth"] = depth(ep, t)
            if "task" in inspect.signature(ds.add_frame).parameters:  # lerobot 0.3: task apart
                ds.add_frame(frame, task=frame.pop("task"))
            else:
                ds.add_frame(frame)
        ds.save_episode()
    if hasattr(ds, "finalize"):
        ds.finalize()

    # what a reader must find
    expected = {
        "lerobot": lerobot.__version__,
        "fps": args.fps,
        "vcodec": args.vcodec,
        "height": H,
        "width": W,
        "joints": JOINTS,
        "episodes": [
            {
                "task": tasks[ep],
                "frames": args.frames,
                "state": [state(ep, t).tolist() for t in range(args.frames)],
                "action": None if args.no_actions else [action(ep, t).tolist() for t in range(args.frames)],
                "first_pixel": image(ep, 0, args.frames)[0, 0].tolist(),
                "mean_rgb": [image(ep, t, args.frames).reshape(-1, 3).mean(0).tolist() for t in range(args.frames)],
                "mean_depth_m": [float(np.round(depth_m(ep, t) * 100).mean() / 100) for t in range(args.frames)]
                if args.depth else None,
            }
            for ep in range(args.episodes)
        ],
    }
    (out / "expected.json").write_text(json.dumps(expected, indent=1))

    # read back through the library itself
    back = LeRobotDataset("modar/fixture", root=out)
    assert back.num_episodes == args.episodes and back.num_frames == args.episodes * args.frames
    print(f"wrote {out}: {back.num_episodes} episodes, {back.num_frames} frames, lerobot {lerobot.__version__}, "
          f"codec {args.vcodec}")


if __name__ == "__main__":
    main()
