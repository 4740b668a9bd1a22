"""`modar serve` under load: concurrent clients for a bounded time, one killed mid-request
every so often, malformed requests mixed in. Loopback only; stops by itself.

    scripts/serve-load --minutes 10 --clients 8 --json docs/results/serve-load.json

Starts `modar serve` on 127.0.0.1 (any free port) with the given checkpoint, runs
--clients client processes (openpi-client's msgpack_numpy packer over the websockets
package, as WebsocketClientPolicy does), each sending observations with its own seeds:
1 in 10 malformed (a missing key, a NaN state, a wrong dtype, an unknown task, bytes that
are not MessagePack), expected to come back as an error naming the key; the rest expected
to come back with a [16, 14] chunk and the request's own seed echoed (a reply for another
client's request would carry another seed). Every --kill-every seconds one client process
is killed with SIGKILL while its request is in flight, and a new one takes its place. The
server's RSS is sampled every 5 s. At the end the server gets SIGINT and must exit 0.
Prints (and with --json writes) the figures; exits 1 when a check fails.
"""

import argparse
import json
import multiprocessing as mp
import os
import random
import re
import signal
import subprocess
import sys
import time

import numpy as np
from openpi_client import msgpack_numpy
from websockets.sync.client import connect


def observation(rng, seed, dim):
    return {
        "images": {"cam_high": rng.integers(0, 256, size=(240, 320, 3), dtype=np.uint8)},
        "depth": rng.uniform(0.5, 1.5, size=(240, 320)).astype(np.float32),
        "state": (rng.standard_normal(dim) * 0.1).astype(np.float32),
        "task": int(seed % 3),
        "seed": int(seed),
    }


MALFORMED = [
    ("missing state", lambda o: {k: v for k, v in o.items() if k != "state"}, "missing key `state`"),
    ("NaN state", lambda o: dict(o, state=np.full(o["state"].shape, np.nan, np.float32)), "NaN"),
    ("int depth", lambda o: dict(o, depth=np.zeros((4, 4), np.int64)), "`depth`"),
    ("unknown task", lambda o: dict(o, task="juggle"), "not one of the model's tasks"),
    ("not msgpack", None, "not a MessagePack message"),
]


def client(index, url, dim, deadline, out_path, inflight):
    """One client process: requests until the deadline; one JSON line per reply."""
    rng = np.random.default_rng(index)
    packer = msgpack_numpy.Packer()
    n = 0
    with open(out_path, "a") as out, connect(url, compression=None, max_size=None) as ws:
        msgpack_numpy.unpackb(ws.recv())  # metadata
        while time.time() < deadline:
            seed = index * 1_000_000 + n
            n += 1
            obs = observation(rng, seed, dim)
            bad = MALFORMED[seed % len(MALFORMED)] if rng.random() < 0.1 else None
            if bad is None:
                data = packer.pack(obs)
            elif bad[1] is None:
                data = b"\x85\xa3abc"
            else:
                data = packer.pack(bad[1](obs))
            t = time.perf_counter()
            inflight.value = 1
            ws.send(data)
            try:
                reply = ws.recv(timeout=120)
            except TimeoutError:
                reply = None
            inflight.value = 0
            ms = (time.perf_counter() - t) * 1e3
            rec = {"client": index, "seed": seed, "ms": ms, "malformed": bad[0] if bad else None}
            if reply is None:
                rec["error"] = "no reply within 120 s (lost)"
                rec["ok"] = False
            elif isinstance(reply, str):
                rec["error"] = reply
                rec["ok"] = bad is not None and bad[2] in reply
            else:
                r = msgpack_numpy.unpackb(reply)
                a = r.get("actions")
                rec["echoed_seed"] = r.get("seed")
                rec["ok"] = (
                    bad is None
                    and r.get("seed") == seed
                    and isinstance(a, np.ndarray)
                    and a.shape == (16, dim)
                    and bool(np.isfinite(a).all())
                )
            out.write(json.dumps(rec) + "\n")
            out.flush()


def rss_kb(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--modar", required=True, help="the modar binary")
    ap.add_argument("--checkpoint", default="assets/default/tiny-sim.safetensors")
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--kill-every", type=float, default=30.0)
    ap.add_argument("--work", default="/tmp/modar-serve-load")
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--serve-args", default="", help="more flags for modar serve")
    args = ap.parse_args()
    os.makedirs(args.work, exist_ok=True)
    for f in os.listdir(args.work):
        os.remove(os.path.join(args.work, f))
    server = subprocess.Popen(
        [args.modar, "serve", "--checkpoint", args.checkpoint, "--port", "0", *args.serve_args.split()],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    url = None
    for line in server.stdout:
        m = re.search(r"listening on (ws://\S+)", line)
        if m:
            url = m.group(1)
            break
    if url is None:
        print("serve-load: modar serve did not start:", server.stderr.read(), file=sys.stderr)
        sys.exit(1)
    # Drain the server's output (one line per request) so its pipes never fill.
    lines = {"stdout": [], "stderr": []}

    def drain(stream, key):
        for line in stream:
            lines[key].append(line.rstrip("\n"))

    import threading

    for s, k in [(server.stdout, "stdout"), (server.stderr, "stderr")]:
        threading.Thread(target=drain, args=(s, k), daemon=True).start()
    dim = 14
    start = time.time()
    deadline = start + args.minutes * 60
    procs = {}
    spawned = 0

    def spawn(slot):
        nonlocal spawned
        inflight = mp.Value("i", 0)
        p = mp.Process(
            target=client,
            args=(slot * 100 + spawned, url, dim, deadline, os.path.join(args.work, f"client-{spawned}.jsonl"), inflight),
        )
        p.start()
        spawned += 1
        procs[slot] = (p, inflight)

    for slot in range(args.clients):
        spawn(slot)
    rss = []
    kills = []
    next_kill = start + args.kill_every
    next_rss = start
    rnd = random.Random(0)
    while time.time() < deadline:
        now = time.time()
        if now >= next_rss:
            rss.append((round(now - start, 1), rss_kb(server.pid)))
            next_rss += 5
        if now >= next_kill and now < deadline - 5:
            slot = rnd.randrange(args.clients)
            p, inflight = procs[slot]
            t0 = time.time()
            while inflight.value == 0 and time.time() - t0 < 10:  # wait until it is mid-request
                time.sleep(0.005)
            mid = inflight.value == 1
            os.kill(p.pid, signal.SIGKILL)
            p.join()
            kills.append({"at_s": round(now - start, 1), "mid_request": mid})
            spawn(slot)
            next_kill += args.kill_every
        if server.poll() is not None:
            break
        time.sleep(0.05)
    for p, _ in procs.values():
        p.join(timeout=120)
        if p.is_alive():
            p.kill()
    alive = server.poll() is None
    server.send_signal(signal.SIGINT)
    try:
        code = server.wait(timeout=60)
    except subprocess.TimeoutExpired:
        server.kill()
        code = None
    time.sleep(0.5)
    recs = []
    for f in sorted(os.listdir(args.work)):
        with open(os.path.join(args.work, f)) as fh:
            recs.extend(json.loads(l) for l in fh if l.strip())
    valid = [r for r in recs if r["malformed"] is None]
    bad = [r for r in recs if r["malformed"] is not None]
    lat = np.array([r["ms"] for r in valid]) if valid else np.zeros(1)
    wrong = [r for r in recs if not r["ok"]]
    misrouted = [r for r in valid if r.get("echoed_seed") not in (None, r["seed"])]
    summary = [l for l in lines["stdout"] if l.startswith("shut down:")]
    panics = [l for l in lines["stderr"] if "panicked" in l]
    kb = [k for _, k in rss]
    out = {
        "minutes": args.minutes,
        "clients": args.clients,
        "replies": len(recs),
        "valid_replies": len(valid),
        "malformed_replies": len(bad),
        "wrong_replies": len(wrong),
        "misrouted_replies": len(misrouted),
        "kills": len(kills),
        "kills_mid_request": sum(k["mid_request"] for k in kills),
        "latency_p50_ms": float(np.percentile(lat, 50)),
        "latency_p95_ms": float(np.percentile(lat, 95)),
        "latency_max_ms": float(lat.max()),
        "rss_mb_first_last_max": [kb[0] / 1024, kb[-1] / 1024, max(kb) / 1024] if kb else [],
        "rss_curve_s_mb": [(t, round(k / 1024, 1)) for t, k in rss],
        "server_alive_at_end": alive,
        "server_exit": code,
        "server_summary": summary[-1] if summary else None,
        "server_panics": len(panics),
        "serve_args": args.serve_args,
    }
    text = json.dumps(out)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(json.dumps(out, indent=1) + "\n")
    failed = []
    if wrong:
        failed.append(f"{len(wrong)} replies were not what their request called for, e.g. {wrong[0]}")
    if not alive or code != 0:
        failed.append(f"the server did not survive or stop cleanly (alive {alive}, exit {code})")
    if panics:
        failed.append(f"the server panicked: {panics[0]}")
    if kb and max(kb) > 2 * kb[min(len(kb) - 1, 6)] + 50 * 1024:
        failed.append(f"RSS grew from {kb[min(len(kb) - 1, 6)] // 1024} MB to {max(kb) // 1024} MB")
    if failed:
        print("serve-load: FAILED: " + "; ".join(failed), file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
