// The view's input: the tools, the pointer (steer, drag, draw, pan), the
// wheel, the keys and a gamepad driving the leader, and the commands they send.

import { moved } from "./view-drawing.js";

/** What a role may do in the view. */
export const MAY_STEER = new Set(["operator", "admin"]);

export const input = {
  setTool(tool) {
    this.tool = tool;
    this.preview = null;
    for (const [name, b] of Object.entries(this.toolButtons)) b.classList.toggle("active", name === tool);
    this.canvas.style.cursor = tool === "pointer" ? "crosshair" : "copy";
  },

  bindInput() {
    this.drag = null;
    this.canvas.addEventListener("pointerdown", (e) => this.pointerDown(e));
    this.canvas.addEventListener("pointermove", (e) => this.pointerMove(e));
    this.canvas.addEventListener("pointerup", (e) => this.pointerUp(e));
    this.canvas.addEventListener("dblclick", () => this.finishPoints());
    this.canvas.addEventListener("wheel", (e) => this.wheel(e), { passive: false });
    this.keys = new Set();
    this.onKey = (e) => this.key(e);
    window.addEventListener("keydown", this.onKey);
    window.addEventListener("keyup", this.onKey);
    // The dead-man: no keys held once the page loses focus.
    this.onBlur = () => this.keys.size && (this.keys.clear(), this.drive());
    window.addEventListener("blur", this.onBlur);
    document.addEventListener("visibilitychange", this.onBlur);
  },

  /** A press starts a drag: of the leader, an obstacle, a shape being
   * drawn, or the ground (a pan, or a click once released unmoved). */
  pointerDown(e) {
    this.canvas.setPointerCapture(e.pointerId);
    const [x, y] = this.toWorld(e.offsetX, e.offsetY);
    if (!MAY_STEER.has(this.role)) {
      this.drag = { kind: "pan", px: e.offsetX, py: e.offsetY, cx: this.view.cx, cy: this.view.cy, moved: true };
      return;
    }
    if (this.tool === "circle" || this.tool === "rectangle") {
      this.drag = { kind: "draw", x, y };
      this.preview = { type: this.tool, from: [x, y], to: [x, y] };
      return;
    }
    if (this.tool === "polygon" || this.tool === "path") {
      const points = this.preview?.points ?? [];
      points.push([x, y]);
      this.preview = { type: this.tool, points };
      return;
    }
    if (this.nearLeader(e.offsetX, e.offsetY)) {
      this.drag = { kind: "leader", sent: 0 };
      return;
    }
    const o = this.obstacleAt(x, y);
    this.selected = o?.id ?? null;
    this.deleteButton.disabled = this.selected === null;
    if (o) {
      this.drag = { kind: "obstacle", id: o.id, x, y, dx: 0, dy: 0 };
      return;
    }
    this.drag = { kind: "pan", px: e.offsetX, py: e.offsetY, cx: this.view.cx, cy: this.view.cy, moved: false };
  },

  pointerMove(e) {
    const [x, y] = this.toWorld(e.offsetX, e.offsetY);
    this.pointer = [x, y];
    this.hover = this.vehicleAt(e.offsetX, e.offsetY);
    const drag = this.drag;
    if (!drag) return;
    if (drag.kind === "draw") {
      this.preview.to = [x, y];
    } else if (drag.kind === "leader") {
      // At most ten a second while dragging; the last one on release.
      drag.target = [x, y];
      if (performance.now() - drag.sent > 100) {
        drag.sent = performance.now();
        this.goTo(x, y);
      }
    } else if (drag.kind === "obstacle") {
      drag.dx = x - drag.x;
      drag.dy = y - drag.y;
      this.dragging = { id: drag.id, dx: drag.dx, dy: drag.dy };
    } else if (drag.kind === "pan") {
      const dx = e.offsetX - drag.px, dy = e.offsetY - drag.py;
      if (Math.hypot(dx, dy) > 4) drag.moved = true;
      if (drag.moved) {
        this.follow.checked = false;
        this.view.cx = drag.cx - dx / this.view.scale;
        this.view.cy = drag.cy + dy / this.view.scale;
      }
    }
  },

  pointerUp(e) {
    const d = this.drag;
    this.drag = null;
    if (!d) return;
    const [x, y] = this.toWorld(e.offsetX, e.offsetY);
    if (d.kind === "draw") {
      const shape = this.shapeOf(this.preview);
      this.preview = null;
      if (shape) this.command({ type: "add_obstacle", obstacle: shape });
    } else if (d.kind === "leader") {
      this.goTo(...(d.target ?? [x, y]));
    } else if (d.kind === "obstacle") {
      this.dragging = null;
      const o = this.obstacles.get(d.id);
      if (o && Math.hypot(d.dx, d.dy) * this.view.scale > 2) {
        // Shown where it was dropped at once (the session's event
        // confirms it); put back if the server refuses the move.
        this.obstacles.set(d.id, moved(o, d.dx, d.dy));
        this.command({ type: "move_obstacle", id: d.id, by: { x: d.dx, y: d.dy } }).then((ack) => {
          if (!ack && this.obstacles.has(d.id)) this.obstacles.set(d.id, o);
        });
      }
    } else if (d.kind === "pan" && !d.moved) {
      this.goTo(x, y);
    }
  },

  /** The wheel zooms about the point under the pointer. */
  wheel(e) {
    e.preventDefault();
    const [wx, wy] = this.toWorld(e.offsetX, e.offsetY);
    this.view.scale = Math.max(0.2, Math.min(200, this.view.scale * Math.exp(-e.deltaY * 0.001)));
    const [nx, ny] = this.toWorld(e.offsetX, e.offsetY);
    this.view.cx += wx - nx;
    this.view.cy += wy - ny;
  },

  goTo(x, y) {
    return this.command({ type: "set_leader", leader: { mode: "go_to", target: { x, y } } });
  },

  /** The obstacle a finished drawing describes, in the API's shapes. */
  shapeOf(p) {
    if (!p) return null;
    if (p.type === "circle") {
      const radius = Math.hypot(p.to[0] - p.from[0], p.to[1] - p.from[1]);
      return radius * this.view.scale < 3 ? null : { type: "circle", center: { x: p.from[0], y: p.from[1] }, radius };
    }
    if (p.type === "rectangle") {
      const hx = Math.abs(p.to[0] - p.from[0]) / 2, hy = Math.abs(p.to[1] - p.from[1]) / 2;
      if (Math.min(hx, hy) * this.view.scale < 2) return null;
      return { type: "rectangle", center: { x: (p.from[0] + p.to[0]) / 2, y: (p.from[1] + p.to[1]) / 2 }, half_extents: { x: hx, y: hy }, angle: 0 };
    }
    return null;
  },

  /** Ends a polygon (an obstacle) or a path (the leader's waypoints). */
  finishPoints() {
    const p = this.preview;
    if (!p?.points) return;
    // A double click adds its point twice.
    const points = p.points.filter((q, i, all) => i === 0 || Math.hypot(q[0] - all[i - 1][0], q[1] - all[i - 1][1]) > 1e-9).map(([x, y]) => ({ x, y }));
    this.preview = null;
    if (p.type === "polygon" && points.length >= 3) this.command({ type: "add_obstacle", obstacle: { type: "polygon", vertices: points } });
    if (p.type === "path" && points.length >= 1) {
      const speed = this.description?.leader_limits?.max_speed ?? 1;
      this.command({ type: "set_leader", leader: { mode: "path", waypoints: points, speed, looping: this.loopPath.checked } });
    }
  },

  /** Arrows and WASD drive the leader in velocity mode while held. */
  key(e) {
    if (!MAY_STEER.has(this.role)) return;
    if (e.target instanceof HTMLInputElement || e.target instanceof HTMLTextAreaElement) return;
    if (e.type === "keydown" && e.key === "Enter") return this.finishPoints();
    if (e.type === "keydown" && e.key === "Escape") return (this.preview = null);
    if (e.type === "keydown" && (e.key === "Delete" || e.key === "Backspace") && this.selected !== null) return this.removeSelected();
    const dir = { ArrowUp: [0, 1], w: [0, 1], ArrowDown: [0, -1], s: [0, -1], ArrowLeft: [-1, 0], a: [-1, 0], ArrowRight: [1, 0], d: [1, 0] }[e.key.length === 1 ? e.key.toLowerCase() : e.key];
    if (!dir) return;
    e.preventDefault();
    const had = this.keys.has(e.key);
    if (e.type === "keydown") this.keys.add(e.key);
    else this.keys.delete(e.key);
    if (had !== this.keys.has(e.key)) this.drive();
  },

  drive() {
    clearInterval(this.driving);
    const map = { ArrowUp: [0, 1], w: [0, 1], W: [0, 1], ArrowDown: [0, -1], s: [0, -1], S: [0, -1], ArrowLeft: [-1, 0], a: [-1, 0], A: [-1, 0], ArrowRight: [1, 0], d: [1, 0], D: [1, 0] };
    let vx = 0, vy = 0;
    for (const k of this.keys) {
      vx += map[k]?.[0] ?? 0;
      vy += map[k]?.[1] ?? 0;
    }
    if (this.pad) [vx, vy] = [vx + this.pad[0], vy + this.pad[1]];
    if (!vx && !vy) {
      if (this.wasDriving) this.command({ type: "set_leader", leader: { mode: "hold" } });
      this.wasDriving = false;
      return;
    }
    // Keys give full speed; a stick, as far as it is pushed.
    const n = Math.max(1, Math.hypot(vx, vy)), speed = this.description?.leader_limits?.max_speed ?? 1;
    const send = () => this.command({ type: "set_leader", leader: { mode: "velocity", velocity: { x: (vx / n) * speed, y: (vy / n) * speed } } });
    send();
    this.wasDriving = true;
    // Again before the server's dead-man (teleop_timeout of sim time) runs out.
    const timeout = this.description?.leader_limits?.teleop_timeout ?? 0.5;
    const rtf = this.description?.session?.real_time_factor ?? 1;
    this.driving = setInterval(send, Math.max(20, Math.min(200, (400 * timeout) / rtf)));
  },

  removeSelected() {
    const id = this.selected;
    this.selected = null;
    this.deleteButton.disabled = true;
    return this.command({ type: "remove_obstacle", id });
  },

  /** A gamepad's left stick drives like the arrow keys. */
  pollGamepad() {
    if (!MAY_STEER.has(this.role) || !navigator.getGamepads) return;
    const pad = [...navigator.getGamepads()].find((p) => p && p.connected);
    let next = null;
    if (pad && pad.axes.length >= 2) {
      const [ax, ay] = [pad.axes[0], -pad.axes[1]];
      if (Math.hypot(ax, ay) > 0.15) next = [ax, ay];
    }
    const changed = (next === null) !== (this.pad === null) || (next && Math.hypot(next[0] - this.pad[0], next[1] - this.pad[1]) > 0.05);
    if (changed) {
      this.pad = next;
      this.drive();
    }
  },
};
