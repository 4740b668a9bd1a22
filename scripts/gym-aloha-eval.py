"""Evaluates a policy served by `modar serve` in gym-aloha's own Python environment (the
PyPI package, with the MuJoCo and dm_control it installs), through the real openpi-client
(WebsocketClientPolicy), as ACT's and LeRobot's evaluations run ALOHA: `max_episode_steps`
400, an episode solved when gym-aloha's reward reaches 4 (its `is_success`).

    .gym-aloha-venv/bin/python scripts/gym-aloha-eval.py --url ws://127.0.0.1:8000 \
        --task transfer_cube --episodes 50 --seed 1000000 --json out.jsonl

Each request holds the `top` camera's pixels (gym-aloha's physics rendering that camera at
the size of the checkpoint's training camera, from the server's metadata; --native sends
gym-aloha's own 480x640 observation and lets the server resize),
the depth of the same camera from gym-aloha's physics (the checkpoint observes depth; the
Gym observation carries none), `agent_pos` as `state`, the task, and `seed` = episode seed
plus the request's number in the episode: the noise `modar sim eval` samples with, so the
two evaluations differ only in the simulator they run. The first `replan_every` actions
of each chunk are executed (the metadata's sampling). Prints a table line per task and
writes one JSON line per task (successes, Wilson interval, per-episode best reward and the
initial object poses gym-aloha drew); with --first-frame F, the first observation of the
first episode as raw RGB bytes, for comparing the two simulators' pictures.
"""

import argparse
import json
import math
import os
import sys
import time
import warnings

# headless rendering (the machines this runs on have no display), as modar-sim renders
os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np

import gym_aloha  # noqa: F401  (registers the environments)
from gym_aloha.constants import DT
from openpi_client import websocket_client_policy

ENVS = {"transfer_cube": "gym_aloha/AlohaTransferCube-v0", "insertion": "gym_aloha/AlohaInsertion-v0"}


def wilson(k, n, z=1.959963984540054):
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def objects(env):
    """The free bodies' poses (x y z qw qx qy qz) gym-aloha's reset placed."""
    qpos = env.unwrapped._env.physics.data.qpos
    n = (len(qpos) - 16) // 7
    return [qpos[16 + 7 * k : 16 + 7 * (k + 1)].tolist() for k in range(n)]


def camera_rgb(obs, physics, size):
    """The `top` camera: gym-aloha's observation (always 480x640), or the same camera
    rendered by its physics at `size` (the checkpoint's training camera)."""
    if size == (480, 640) and obs["pixels"]["top"].size:
        return obs["pixels"]["top"]
    return physics.render(height=size[0], width=size[1], camera_id="top")


def skip_unseen_renders(env):
    """gym-aloha's task renders three 480x640 cameras (top, angle, front_close) at every
    control step, 1.2 s of every 1.5 s an episode step takes here; the policy sees the top
    camera once per replanning, rendered at request time from the same physics. Rendering
    only reads the state (MuJoCo's scene update), so the episodes are unchanged without
    them: the task's observation keeps its joint positions, velocities and object state
    (its own getters) and an empty image. --render-every-step keeps gym-aloha's renders."""
    task = env.unwrapped._env.task

    def get_observation(physics):
        return {
            "qpos": task.get_qpos(physics),
            "qvel": task.get_qvel(physics),
            "env_state": task.get_env_state(physics),
            "images": {"top": np.zeros((0, 0, 3), dtype=np.uint8)},
        }

    task.get_observation = get_observation
    # gymnasium's checker would warn at every step that the empty image is not in the
    # observation space the environment declares; nothing here reads it
    warnings.filterwarnings("ignore", message=".*not within the observation space")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--url", required=True)
    ap.add_argument("--task", choices=sorted(ENVS), action="append", help="repeat for both (default: both)")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1_000_000, help="first episode seed (numpy's, as env.reset(seed=))")
    ap.add_argument("--steps", type=int, default=400, help="max_episode_steps (ACT and LeRobot: 400)")
    ap.add_argument("--native", action="store_true", help="send gym-aloha's 480x640 frames (the server resizes)")
    ap.add_argument("--json", help="write one JSON line per task here")
    ap.add_argument("--first-frame", help="write the first observation's RGB bytes here")
    ap.add_argument("--render-every-step", action="store_true",
                    help="keep gym-aloha's three 480x640 renders at every step (the same episodes, ~8x slower)")
    args = ap.parse_args()
    policy = websocket_client_policy.WebsocketClientPolicy(host=args.url)
    meta = policy.get_server_metadata()
    replan = meta["sampling"].get("replan_every") or meta["action_horizon"]
    camera = meta.get("training_camera") or {}
    size = (480, 640) if args.native or not camera else (camera["height"], camera["width"])
    lines = []
    for task in args.task or sorted(ENVS, reverse=True):
        name = f"aloha_{task}"
        if name not in meta["tasks"]:
            sys.exit(f"gym-aloha-eval: the served checkpoint was trained on {meta['tasks']}, not {name}")
        env = gym.make(ENVS[task], obs_type="pixels_agent_pos", max_episode_steps=args.steps)
        physics = env.unwrapped._env.physics
        if not args.render_every_step:
            skip_unseen_renders(env)
        start = time.time()
        episodes, latency = [], []
        for i in range(args.episodes):
            seed = args.seed + i
            obs, info = env.reset(seed=seed)
            if i == 0 and args.first_frame:
                with open(args.first_frame, "wb") as f:
                    f.write(np.ascontiguousarray(camera_rgb(obs, physics, size), dtype=np.uint8).tobytes())
            first = objects(env)
            queue, best, calls, solved_at = [], 0.0, 0, None
            for t in range(args.steps):
                if not queue:
                    depth = physics.render(height=size[0], width=size[1], camera_id="top", depth=True)
                    request = {
                        "images": {"top": camera_rgb(obs, physics, size)},
                        "depth": np.asarray(depth, dtype=np.float32),
                        "state": np.asarray(obs["agent_pos"], dtype=np.float32),
                        "prompt": name,
                        "seed": seed + calls,
                    }
                    sent = time.time()
                    reply = policy.infer(request)
                    latency.append(1000 * (time.time() - sent))
                    calls += 1
                    actions = np.asarray(reply["actions"], dtype=np.float64)
                    queue = list(actions[:replan])
                obs, reward, terminated, truncated, info = env.step(queue.pop(0))
                best = max(best, float(reward))
                if info["is_success"] and solved_at is None:
                    solved_at = t
                if terminated or truncated:
                    break
            episodes.append(
                {"seed": seed, "success": solved_at is not None, "best_reward": best, "solved_at": solved_at,
                 "requests": calls, "objects": first}
            )
        ok = sum(e["success"] for e in episodes)
        lo, hi = wilson(ok, len(episodes))
        latency.sort()
        line = {
            "simulator": "gym-aloha",
            "task": name,
            "episodes": len(episodes),
            "first_seed": args.seed,
            "episode_steps": args.steps,
            "image_size": list(size),
            "replan_every": replan,
            "control_dt": DT,
            "renders": "every step" if args.render_every_step else "at requests",
            "successes": ok,
            "rate": ok / len(episodes),
            "wilson95": [lo, hi],
            "request_ms_p50": latency[len(latency) // 2] if latency else None,
            "request_ms_p95": latency[int(0.95 * (len(latency) - 1))] if latency else None,
            "wall_secs": time.time() - start,
            "checkpoint": meta.get("checkpoint"),
            "per_episode": episodes,
        }
        lines.append(line)
        print(
            f"{name:<20} {ok:>3}/{len(episodes)} {100 * ok / len(episodes):>4.0f}%  "
            f"95% {100 * lo:.0f}-{100 * hi:.0f}%  {line['wall_secs']:.0f} s  (gym-aloha, {meta.get('checkpoint')})"
        )
    if args.json:
        with open(args.json, "w") as f:
            for line in lines:
                f.write(json.dumps(line) + "\n")


if __name__ == "__main__":
    main()
