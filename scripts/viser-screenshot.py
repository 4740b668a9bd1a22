#!/usr/bin/env python3
"""Screenshots a viser page with headless Chromium (Debian's `chromium`), for docs/.

    .viser-venv/bin/python scripts/viser-screenshot.py URL OUT.png [--wait 12] [--size 1600x1000]

Chromium's own --screenshot fires before the websocket scene has arrived and faded in,
so this drives it over the DevTools protocol: open the page, wait in real time, capture.
Uses the `websockets` package that viser depends on.
"""

import argparse
import asyncio
import base64
import json
import shutil
import subprocess
import tempfile
import time
import urllib.request

import websockets


async def capture(ws_url, url, out, wait, w, h):
    async with websockets.connect(ws_url, max_size=64 << 20) as ws:
        n = 0

        async def call(method, **params):
            nonlocal n
            n += 1
            await ws.send(json.dumps({"id": n, "method": method, "params": params}))
            while True:
                msg = json.loads(await ws.recv())
                if msg.get("id") == n:
                    return msg.get("result", {})

        await call("Emulation.setDeviceMetricsOverride", width=w, height=h, deviceScaleFactor=1, mobile=False)
        await call("Page.navigate", url=url)
        await asyncio.sleep(wait)
        shot = await call("Page.captureScreenshot", format="png")
        with open(out, "wb") as f:
            f.write(base64.b64decode(shot["data"]))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("out")
    ap.add_argument("--wait", type=float, default=12.0)
    ap.add_argument("--size", default="1600x1000")
    args = ap.parse_args()
    w, h = map(int, args.size.split("x"))
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        raise SystemExit("chromium not found: apt-get install chromium")
    port = 9333
    with tempfile.TemporaryDirectory() as profile:
        proc = subprocess.Popen(
            [browser, "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             f"--remote-debugging-port={port}", f"--user-data-dir={profile}", f"--window-size={w},{h}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            for _ in range(100):
                try:
                    tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json"))
                    page = next(t for t in tabs if t.get("type") == "page")
                    break
                except Exception:
                    time.sleep(0.2)
            else:
                raise SystemExit("chromium did not open its DevTools port")
            asyncio.run(capture(page["webSocketDebuggerUrl"], args.url, args.out, args.wait, w, h))
        finally:
            proc.terminate()
            proc.wait(timeout=10)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
