"""Checks `modar serve` with the client robot code uses: openpi-client's
WebsocketClientPolicy (the PyPI package, 0.1.2), never a reimplementation.

    .openpi-venv/bin/python scripts/openpi-client-check.py --url ws://127.0.0.1:8000
    .openpi-venv/bin/python scripts/openpi-client-check.py --url ws://127.0.0.1:8000 --bench 100 --clients 4

The round trip: the metadata, a 480x640 HWC camera frame (gym-aloha's `top` size, resized
by the server), depth and state, the action chunk's shape and dtype, the same chunk twice
under a fixed seed and another under another seed, error replies (raised by the client as
RuntimeError) naming the key while the connection goes on. With --bench: latency p50/p95
over N requests from one client, then throughput with --clients clients at once. Prints
one JSON line with the figures; exits 1 on a failed check.
"""

import argparse
import json
import sys
import threading
import time

import numpy as np
from openpi_client import websocket_client_policy


def observation(meta, rng, seed=None, height=480, width=640):
    obs = {
        "images": {"cam_high": rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)},
        "depth": rng.uniform(0.5, 1.5, size=(height, width)).astype(np.float32),
        "state": np.zeros(meta["action_dim"], dtype=np.float32),
        "prompt": meta["tasks"][0],
    }
    if seed is not None:
        obs["seed"] = seed
    return obs


def expect_error(policy, obs, needle):
    try:
        policy.infer(obs)
    except RuntimeError as e:
        if needle not in str(e):
            raise AssertionError(f"the error {e!r} does not name {needle!r}") from e
        return str(e)
    raise AssertionError(f"a request that should fail ({needle}) was answered")


def round_trip(url):
    policy = websocket_client_policy.WebsocketClientPolicy(host=url)
    meta = policy.get_server_metadata()
    horizon, dim = meta["action_horizon"], meta["action_dim"]
    assert len(meta["joint_names"]) == dim, meta["joint_names"]
    assert meta["sampling"]["action_samples"] >= 1, meta["sampling"]
    rng = np.random.default_rng(0)
    obs = observation(meta, rng, seed=11)
    a = policy.infer(obs)
    actions = a["actions"]
    assert isinstance(actions, np.ndarray), type(actions)
    assert actions.shape == (horizon, dim) and actions.dtype == np.float32, (actions.shape, actions.dtype)
    assert np.isfinite(actions).all()
    assert a["server_timing"]["infer_ms"] > 0
    b = policy.infer(obs)["actions"]
    assert np.array_equal(actions, b), "the same seed gave another chunk"
    obs["seed"] = 12
    c = policy.infer(obs)["actions"]
    assert not np.array_equal(actions, c), "another seed gave the same chunk"
    # CHW and float images are read too
    chw = dict(obs)
    chw["images"] = {"cam_high": np.transpose(obs["images"]["cam_high"], (2, 0, 1)).copy()}
    chw["seed"] = 11
    assert np.array_equal(policy.infer(chw)["actions"], actions), "CHW should read as the same image"
    errors = []
    bad = dict(obs)
    del bad["state"]
    errors.append(expect_error(policy, bad, "missing key `state`"))
    bad = dict(obs, state=np.zeros(3, dtype=np.float32))
    errors.append(expect_error(policy, bad, f"expects {dim} joint positions"))
    bad = dict(obs, state=np.full(dim, np.nan, dtype=np.float32))
    errors.append(expect_error(policy, bad, "NaN"))
    bad = dict(obs, prompt="no such task")
    errors.append(expect_error(policy, bad, "is not one of the model's tasks"))
    bad = dict(obs, images={"cam_high": np.zeros((4, 4), dtype=np.uint8)})
    errors.append(expect_error(policy, bad, "no camera image"))
    # the connection goes on after the errors
    assert np.array_equal(policy.infer(dict(obs, seed=11))["actions"], actions)
    return policy, meta, {"actions_shape": list(actions.shape), "errors": errors}


def bench(url, meta, requests, clients):
    rng = np.random.default_rng(1)
    policy = websocket_client_policy.WebsocketClientPolicy(host=url)
    policy.infer(observation(meta, rng))  # warm-up
    lat = []
    for _ in range(requests):
        obs = observation(meta, rng)
        t = time.perf_counter()
        policy.infer(obs)
        lat.append((time.perf_counter() - t) * 1e3)
    lat = np.array(lat)
    per_client = max(1, requests // clients)
    done = []

    def run():
        p = websocket_client_policy.WebsocketClientPolicy(host=url)
        r = np.random.default_rng(threading.get_ident() % 2**32)
        for _ in range(per_client):
            p.infer(observation(meta, r))
        done.append(per_client)

    threads = [threading.Thread(target=run) for _ in range(clients)]
    t = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    secs = time.perf_counter() - t
    assert sum(done) == per_client * clients, done
    return {
        "requests": requests,
        "p50_ms": float(np.percentile(lat, 50)),
        "p95_ms": float(np.percentile(lat, 95)),
        "clients": clients,
        "concurrent_requests": per_client * clients,
        "throughput_per_s": per_client * clients / secs,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", required=True, help="ws://HOST:PORT of modar serve")
    ap.add_argument("--bench", type=int, default=0, help="requests to time (0: the round trip only)")
    ap.add_argument("--clients", type=int, default=4)
    args = ap.parse_args()
    _, meta, out = round_trip(args.url)
    out["server"] = meta["server"]
    out["tasks"] = meta["tasks"]
    if args.bench > 0:
        out["bench"] = bench(args.url, meta, args.bench, args.clients)
    print(json.dumps(out))


if __name__ == "__main__":
    try:
        main()
    except AssertionError as e:
        print(f"openpi-client-check: FAILED: {e}", file=sys.stderr)
        sys.exit(1)
