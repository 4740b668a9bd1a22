#!/usr/bin/env python3
"""The 3D browser view of ModAR Workbench: a viser server driven over stdin/stdout.

`modar inspect --viser` starts this as a subprocess and streams one inference to it. The
protocol is JSON lines (docs/architecture.md, "3D browser view"):

- on start, one line `{"event": "ready", "url": "http://HOST:PORT", "viser": VERSION}`;
- then one request per line, `{"id": N, "cmd": NAME, ...}`, each answered by one line
  `{"id": N, "ok": true}` or `{"id": N, "ok": false, "error": "..."}`, in order.

Commands:
- `robot` {urdf}: load the URDF robot (viser's ViserUrdf, yourdfpy) under /robot.
- `joints` {names, values}: set joint positions by name (others keep theirs).
- `points` {name, xyz, rgb, size, step?}: a point cloud; `xyz` flat [x, y, z, ...] in
  metres (world frame), `rgb` flat bytes per point or one [r, g, b].
- `lines` {name, xyz, rgb, thickness, step?}: line segments, `xyz` flat pairs of points.
- `path` {name, xyz, rgb, thickness, step?}: a polyline through the points.
- `title` {text}: the caption in the GUI panel.
- `camera` {position, look_at}: where browsers' views start (and move connected ones).
- `shutdown`: answer, then stop the server and exit.

A node sent with `step` belongs to the denoising step `step` of the stream `name`: the
GUI's "denoising step" slider shows, for every stream, its latest node at or before the
slider's step (as Rerun's timeline does), so every stream moves together.

The process exits when stdin closes (the parent is gone).
"""

import argparse
import json
import sys
import threading
from pathlib import Path

import numpy as np
import viser


def _colors(rgb, n):
    a = np.asarray(rgb, dtype=np.uint8)
    if a.size == 3:
        return np.tile(a.reshape(1, 3), (max(n, 1), 1))
    if a.size != 3 * n:
        raise ValueError(f"{a.size} colour values for {n} points")
    return a.reshape(n, 3)


def _points(xyz):
    p = np.asarray(xyz, dtype=np.float32)
    if p.size % 3:
        raise ValueError(f"{p.size} coordinates are not xyz triples")
    return p.reshape(-1, 3)


class Scene:
    def __init__(self, server):
        self.server = server
        self.urdf = None
        self.cfg = {}
        self.lock = threading.Lock()
        # stream name -> {step: handle}
        self.stepped = {}
        self.title = server.gui.add_markdown("ModAR Workbench")
        self.slider = server.gui.add_slider("denoising step", min=0, max=1, step=1, initial_value=1, disabled=True)
        self.slider.on_update(lambda _: self.show_step(self.slider.value))

    def show_step(self, value):
        with self.lock:
            for steps in self.stepped.values():
                shown = max((s for s in steps if s <= value), default=None)
                for s, h in steps.items():
                    h.visible = s == shown

    def add(self, name, step, make):
        if step is None:
            make(name, True)
            return
        step = int(step)
        handle = make(f"{name}/step_{step:04d}", False)
        with self.lock:
            self.stepped.setdefault(name, {})[step] = handle
            top = max(max(s) for s in self.stepped.values())
        if top > self.slider.max or self.slider.disabled:
            self.slider.max = max(top, 1)
            self.slider.disabled = False
            self.slider.value = top
        self.show_step(self.slider.value)

    def handle(self, req):
        cmd = req.get("cmd")
        if cmd == "robot":
            from viser.extras import ViserUrdf

            path = Path(req["urdf"])
            if not path.is_file():
                raise ValueError(f"no URDF at {path}")
            self.urdf = ViserUrdf(self.server, path, root_node_name="/robot")
            self.cfg = {n: 0.0 for n in self.urdf.get_actuated_joint_names()}
            self.urdf.update_cfg(np.zeros(len(self.cfg)))
        elif cmd == "joints":
            if self.urdf is None:
                raise ValueError("no robot loaded (send `robot` first)")
            names, values = req["names"], req["values"]
            if len(names) != len(values):
                raise ValueError(f"{len(names)} joint names for {len(values)} values")
            known = [n for n in names if n in self.cfg]
            if not known:
                raise ValueError(f"none of the joints {names[:3]}... is in the URDF")
            for n, v in zip(names, values):
                if n in self.cfg:
                    self.cfg[n] = float(v)
            self.urdf.update_cfg(np.array([self.cfg[n] for n in self.urdf.get_actuated_joint_names()]))
        elif cmd == "points":
            pts = _points(req["xyz"])
            cols = _colors(req["rgb"], len(pts))
            size = float(req.get("size", 0.01))
            self.add(req["name"], req.get("step"), lambda n, vis: self.server.scene.add_point_cloud(
                n, pts, cols, point_size=size, point_shape="circle", visible=vis))
        elif cmd in ("lines", "path"):
            pts = _points(req["xyz"])
            if cmd == "path":
                if len(pts) < 2:
                    raise ValueError("a path needs two points")
                pts = np.stack([pts[:-1], pts[1:]], axis=1).reshape(-1, 3)
            if len(pts) % 2:
                raise ValueError("line segments need pairs of points")
            segs = pts.reshape(-1, 2, 3)
            cols = _colors(req["rgb"], len(segs))
            cols = np.repeat(cols[:, None, :], 2, axis=1)
            thickness = float(req.get("thickness", 0.004))
            self.add(req["name"], req.get("step"), lambda n, vis: self.server.scene.add_line_segments(
                n, segs, cols, thickness=thickness, visible=vis))
        elif cmd == "camera":
            pos, look = tuple(map(float, req["position"])), tuple(map(float, req["look_at"]))
            cam = self.server.initial_camera
            cam.position, cam.look_at, cam.up = pos, look, (0.0, 0.0, 1.0)
            for client in self.server.get_clients().values():
                client.camera.position, client.camera.look_at = pos, look
        elif cmd == "title":
            self.title.content = str(req["text"])
        else:
            raise ValueError(f"unknown command `{cmd}`")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8080)
    args = ap.parse_args()
    # The protocol owns stdout; viser's banner and logs go to stderr.
    out = sys.stdout
    sys.stdout = sys.stderr
    server = viser.ViserServer(host=args.host, port=args.port, verbose=False)
    server.scene.set_up_direction("+z")
    server.scene.add_grid("/grid", width=2.0, height=2.0, cell_size=0.1, position=(0.0, 0.0, 0.0))
    scene = Scene(server)
    port = server.get_port()
    out.write(json.dumps({"event": "ready", "url": f"http://{args.host}:{port}", "viser": viser.__version__}) + "\n")
    out.flush()
    for line in sys.stdin:
        line = line.strip()
        if not line:
            continue
        rid = None
        try:
            req = json.loads(line)
            rid = req.get("id")
            if req.get("cmd") == "shutdown":
                out.write(json.dumps({"id": rid, "ok": True}) + "\n")
                out.flush()
                break
            scene.handle(req)
            reply = {"id": rid, "ok": True}
        except Exception as e:  # every failure goes back to the caller, named
            reply = {"id": rid, "ok": False, "error": f"{type(e).__name__}: {e}"}
        out.write(json.dumps(reply) + "\n")
        out.flush()
    server.stop()


if __name__ == "__main__":
    main()
