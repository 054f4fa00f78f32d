// A session's view: the formation drawn on a canvas at the display's
// frame rate, interpolating between the states streamed over our
// WebSocket, with the leader, its path and target, the obstacles, the
// neighbour links and short trails; pan, zoom and follow; a click sends
// the leader there; pause, resume and step; the formation error plotted.

import { el } from "./dom.js";

const TRAIL = 40;

/** The colour of a vehicle by its formation error: green at 0, red from 5 units. */
function errorColour(e) {
  const t = Math.max(0, Math.min(1, (e ?? 0) / 5));
  const r = Math.round(80 + 175 * t), g = Math.round(210 - 140 * t), b = Math.round(120 - 60 * t);
  return `rgb(${r},${g},${b})`;
}

const lerp = (a, b, t) => a + (b - a) * t;
const lerpAngle = (a, b, t) => {
  let d = b - a;
  while (d > Math.PI) d -= 2 * Math.PI;
  while (d < -Math.PI) d += 2 * Math.PI;
  return a + d * t;
};

export class SessionView {
  constructor(api, id, root, { onAuth } = {}) {
    this.api = api;
    this.id = id;
    this.onAuth = onAuth;
    this.obstacles = new Map();
    this.links = [];
    this.bodyRadius = 0.5;
    this.prev = null;
    this.cur = null;
    this.trails = [];
    this.history = [];
    this.view = { cx: 0, cy: 0, scale: 10, fitted: false };
    this.follow = el("input", { type: "checkbox" });
    this.canvas = el("canvas", { class: "scene" });
    this.plot = el("canvas", { class: "plot" });
    this.info = el("div", { class: "muted" }, "connecting…");
    this.message = el("div", { class: "error" });
    this.pauseButton = el("button", { onclick: () => this.command({ type: this.paused ? "resume" : "pause" }) }, "pause");
    this.stepButton = el("button", { onclick: () => this.step() }, "step");
    root.append(
      el(
        "div",
        { class: "view" },
        this.canvas,
        el(
          "div",
          { class: "side" },
          el("section", {}, el("h3", {}, `Session ${id}`), this.info),
          el(
            "section",
            {},
            el("h3", {}, "Steer"),
            el("div", { class: "row" }, this.pauseButton, this.stepButton, el("label", {}, this.follow, " follow the leader")),
            el("p", { class: "muted" }, "Click to send the leader there; drag to pan, wheel to zoom."),
            this.message,
          ),
          el("section", {}, el("h3", {}, "Formation error (max, rms)"), this.plot),
        ),
      ),
    );
    this.bindInput();
    this.stream = api.stream(id, {
      onDescription: (d) => this.describe(d),
      onState: (s) => this.state(s),
      onEvent: (e) => this.event(e),
      onStatus: (s, detail) => this.connection(s, detail),
    });
    this.frame = requestAnimationFrame((t) => this.draw(t));
    // What the tests read: the last drawn scene, in world and screen terms.
    window.formationView = this;
  }

  close() {
    cancelAnimationFrame(this.frame);
    this.stream.close();
    if (window.formationView === this) delete window.formationView;
  }

  connection(s, detail) {
    const c = document.getElementById("conn");
    if (c) {
      c.className = `conn ${s}`;
      c.textContent = s === "live" ? "live" : `${s}${detail ? `: ${detail}` : ""}`;
    }
  }

  describe(d) {
    this.description = d;
    this.paused = d.session.status === "paused";
    this.obstacles = new Map(d.obstacles.map((o) => [o.id, o]));
    const vehicles = d.spec.formation?.vehicles ?? [];
    this.links = vehicles.flatMap((v, i) => (v.neighbours ?? []).map((n) => [i, n.index]));
    this.bodyRadius = d.spec.params?.vehicle?.body_radius ?? this.bodyRadius;
    this.leader = d.leader;
    this.updateButtons();
  }

  state(s) {
    const now = performance.now();
    this.prev = this.cur;
    this.cur = { ...s, at: now };
    this.leader = s.leader;
    this.paused = s.paused;
    if (this.trails.length !== s.vehicles.length) this.trails = s.vehicles.map(() => []);
    s.vehicles.forEach((v, i) => {
      const t = this.trails[i];
      t.push([v.x, v.y]);
      if (t.length > TRAIL) t.shift();
    });
    this.history.push([s.sim_time, s.metrics.formation_error_max, s.metrics.formation_error_rms]);
    while (this.history.length && this.history[0][0] < s.sim_time - 60) this.history.shift();
    if (this.history.length && this.history.at(-1)[0] < this.history[0][0]) this.history = [this.history.at(-1)];
    if (!this.view.fitted) this.fit(s);
    const m = s.metrics;
    this.info.textContent = `tick ${s.tick} · t = ${s.sim_time.toFixed(2)} s · ${s.vehicles.length} vehicles · error max ${m.formation_error_max.toFixed(3)}, rms ${m.formation_error_rms.toFixed(3)} · contacts ${m.contacts}${s.paused ? " · paused" : ""}`;
    this.updateButtons();
  }

  event(e) {
    const ev = e.event;
    switch (ev.kind) {
      case "obstacle_added":
      case "obstacle_replaced":
      case "obstacle_moved":
        this.obstacles.set(ev.obstacle.id, ev.obstacle);
        break;
      case "obstacle_removed":
        this.obstacles.delete(ev.id);
        break;
      case "paused":
        this.paused = true;
        break;
      case "resumed":
        this.paused = false;
        break;
    }
    this.updateButtons();
  }

  updateButtons() {
    this.pauseButton.textContent = this.paused ? "resume" : "pause";
    this.stepButton.disabled = !this.paused;
  }

  async command(c) {
    this.message.textContent = "";
    try {
      return await this.stream.send(c);
    } catch (err) {
      if (err.status === 401 || err.code === "unauthorized") this.onAuth?.(err.message);
      this.message.textContent = err.field ? `${err.field}: ${err.message}` : err.message;
    }
  }

  async step() {
    this.message.textContent = "";
    try {
      await this.api.advance(this.id, 1);
    } catch (err) {
      this.message.textContent = err.message;
    }
  }

  /** Frames the vehicles and the leader. */
  fit(s) {
    const xs = s.vehicles.map((v) => v.x).concat([s.leader.position.x]);
    const ys = s.vehicles.map((v) => v.y).concat([s.leader.position.y]);
    const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
    const r = this.canvas.getBoundingClientRect();
    this.view.cx = (x0 + x1) / 2;
    this.view.cy = (y0 + y1) / 2;
    this.view.scale = Math.max(0.5, Math.min(60, 0.7 * Math.min(r.width / Math.max(x1 - x0, 5), r.height / Math.max(y1 - y0, 5))));
    this.view.fitted = true;
  }

  /** World to canvas pixels (CSS pixels), y up. */
  toScreen(x, y) {
    const r = this.canvas.getBoundingClientRect();
    return [r.width / 2 + (x - this.view.cx) * this.view.scale, r.height / 2 - (y - this.view.cy) * this.view.scale];
  }

  toWorld(px, py) {
    const r = this.canvas.getBoundingClientRect();
    return [this.view.cx + (px - r.width / 2) / this.view.scale, this.view.cy - (py - r.height / 2) / this.view.scale];
  }

  bindInput() {
    let drag = null;
    this.canvas.addEventListener("pointerdown", (e) => {
      drag = { x: e.offsetX, y: e.offsetY, cx: this.view.cx, cy: this.view.cy, moved: false };
      this.canvas.setPointerCapture(e.pointerId);
    });
    this.canvas.addEventListener("pointermove", (e) => {
      if (!drag) return;
      const dx = e.offsetX - drag.x, dy = e.offsetY - drag.y;
      if (Math.hypot(dx, dy) > 4) drag.moved = true;
      if (drag.moved) {
        this.view.cx = drag.cx - dx / this.view.scale;
        this.view.cy = drag.cy + dy / this.view.scale;
      }
    });
    this.canvas.addEventListener("pointerup", (e) => {
      if (drag && !drag.moved) {
        const [x, y] = this.toWorld(e.offsetX, e.offsetY);
        this.command({ type: "set_leader", leader: { mode: "go_to", target: { x, y } } });
      }
      drag = null;
    });
    this.canvas.addEventListener(
      "wheel",
      (e) => {
        e.preventDefault();
        const [wx, wy] = this.toWorld(e.offsetX, e.offsetY);
        this.view.scale = Math.max(0.2, Math.min(200, this.view.scale * Math.exp(-e.deltaY * 0.001)));
        const [nx, ny] = this.toWorld(e.offsetX, e.offsetY);
        this.view.cx += wx - nx;
        this.view.cy += wy - ny;
      },
      { passive: false },
    );
  }

  /** The vehicles as they are drawn now: between the last two states. */
  vehiclesNow(now) {
    if (!this.cur) return [];
    if (!this.prev || this.prev.vehicles.length !== this.cur.vehicles.length) return this.cur.vehicles;
    const span = Math.max(1, this.cur.at - this.prev.at);
    const t = Math.min(1, (now - this.cur.at) / span);
    return this.cur.vehicles.map((v, i) => {
      const p = this.prev.vehicles[i];
      return {
        ...v,
        x: lerp(p.x, v.x, t),
        y: lerp(p.y, v.y, t),
        theta: lerpAngle(p.theta, v.theta, t),
        handle: { x: lerp(p.handle.x, v.handle.x, t), y: lerp(p.handle.y, v.handle.y, t) },
      };
    });
  }

  draw(now) {
    this.frame = requestAnimationFrame((t) => this.draw(t));
    const c = this.canvas, dpr = window.devicePixelRatio || 1;
    const r = c.getBoundingClientRect();
    if (c.width !== Math.round(r.width * dpr) || c.height !== Math.round(r.height * dpr)) {
      c.width = Math.round(r.width * dpr);
      c.height = Math.round(r.height * dpr);
    }
    const g = c.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, r.width, r.height);
    if (this.follow.checked && this.leader) {
      this.view.cx = this.leader.position.x;
      this.view.cy = this.leader.position.y;
    }
    this.drawGrid(g, r);
    for (const o of this.obstacles.values()) this.drawObstacle(g, o);
    this.drawLeader(g);
    const vehicles = this.vehiclesNow(now);
    g.strokeStyle = "rgba(120,150,180,0.35)";
    g.lineWidth = 1;
    for (const [a, b] of this.links) {
      const va = vehicles[a], vb = vehicles[b];
      if (!va || !vb) continue;
      g.beginPath();
      g.moveTo(...this.toScreen(va.handle.x, va.handle.y));
      g.lineTo(...this.toScreen(vb.handle.x, vb.handle.y));
      g.stroke();
    }
    g.strokeStyle = "rgba(200,200,200,0.18)";
    for (const t of this.trails) {
      if (t.length < 2) continue;
      g.beginPath();
      g.moveTo(...this.toScreen(...t[0]));
      for (const p of t) g.lineTo(...this.toScreen(...p));
      g.stroke();
    }
    const radius = Math.max(2, this.bodyRadius * this.view.scale);
    for (const v of vehicles) {
      const [x, y] = this.toScreen(v.x, v.y);
      g.fillStyle = v.status === "ok" ? errorColour(v.error) : "#ff4040";
      g.beginPath();
      g.arc(x, y, radius, 0, 2 * Math.PI);
      g.fill();
      const [hx, hy] = this.toScreen(v.handle.x, v.handle.y);
      g.strokeStyle = "#e8eef4";
      g.beginPath();
      g.moveTo(x, y);
      g.lineTo(hx, hy);
      g.stroke();
      g.fillStyle = "#e8eef4";
      g.fillRect(hx - 1.5, hy - 1.5, 3, 3);
    }
    this.drawn = { vehicles: vehicles.length, tick: this.cur?.tick ?? null, at: now };
    this.drawPlot();
  }

  drawGrid(g, r) {
    const step = Math.pow(10, Math.ceil(Math.log10(40 / this.view.scale)));
    const [x0, y1] = this.toWorld(0, 0), [x1, y0] = this.toWorld(r.width, r.height);
    g.strokeStyle = "#161d24";
    g.lineWidth = 1;
    g.beginPath();
    for (let x = Math.floor(x0 / step) * step; x <= x1; x += step) {
      const [sx] = this.toScreen(x, 0);
      g.moveTo(sx, 0);
      g.lineTo(sx, r.height);
    }
    for (let y = Math.floor(y0 / step) * step; y <= y1; y += step) {
      const [, sy] = this.toScreen(0, y);
      g.moveTo(0, sy);
      g.lineTo(r.width, sy);
    }
    g.stroke();
  }

  drawObstacle(g, o) {
    g.fillStyle = "rgba(160,120,90,0.55)";
    g.strokeStyle = "#c89a70";
    g.lineWidth = 1.5;
    g.beginPath();
    if (o.type === "circle") {
      const [x, y] = this.toScreen(o.center.x, o.center.y);
      g.arc(x, y, o.radius * this.view.scale, 0, 2 * Math.PI);
      g.fill();
      g.stroke();
      return;
    }
    let points;
    if (o.type === "rectangle") {
      const c = Math.cos(o.angle ?? 0), s = Math.sin(o.angle ?? 0), hx = o.half_extents.x, hy = o.half_extents.y;
      points = [[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]].map(([x, y]) => ({ x: o.center.x + c * x - s * y, y: o.center.y + s * x + c * y }));
    } else {
      points = o.vertices;
    }
    points.forEach((p, i) => (i ? g.lineTo(...this.toScreen(p.x, p.y)) : g.moveTo(...this.toScreen(p.x, p.y))));
    if (o.type !== "polyline") {
      g.closePath();
      g.fill();
    } else {
      g.lineWidth = 3;
    }
    g.stroke();
  }

  drawLeader(g) {
    const l = this.leader;
    if (!l) return;
    const mode = l.mode ?? {};
    g.strokeStyle = "rgba(79,179,255,0.6)";
    g.setLineDash([6, 4]);
    if (mode.mode === "path" && mode.waypoints?.length) {
      g.beginPath();
      mode.waypoints.forEach((p, i) => (i ? g.lineTo(...this.toScreen(p.x, p.y)) : g.moveTo(...this.toScreen(p.x, p.y))));
      if (mode.looping) g.closePath();
      g.stroke();
    }
    if (mode.mode === "go_to" && mode.target) {
      const [tx, ty] = this.toScreen(mode.target.x, mode.target.y);
      g.beginPath();
      g.moveTo(...this.toScreen(l.position.x, l.position.y));
      g.lineTo(tx, ty);
      g.stroke();
      g.setLineDash([]);
      g.beginPath();
      g.moveTo(tx - 6, ty - 6);
      g.lineTo(tx + 6, ty + 6);
      g.moveTo(tx - 6, ty + 6);
      g.lineTo(tx + 6, ty - 6);
      g.stroke();
    }
    g.setLineDash([]);
    const [x, y] = this.toScreen(l.position.x, l.position.y);
    g.fillStyle = "#4fb3ff";
    g.beginPath();
    g.moveTo(x, y - 8);
    g.lineTo(x + 8, y);
    g.lineTo(x, y + 8);
    g.lineTo(x - 8, y);
    g.closePath();
    g.fill();
  }

  drawPlot() {
    const c = this.plot, dpr = window.devicePixelRatio || 1;
    const r = c.getBoundingClientRect();
    if (c.width !== Math.round(r.width * dpr)) {
      c.width = Math.round(r.width * dpr);
      c.height = Math.round(r.height * dpr);
    }
    const g = c.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, r.width, r.height);
    const h = this.history;
    if (h.length < 2) return;
    const t0 = h[0][0], t1 = h.at(-1)[0];
    const top = Math.max(1e-9, ...h.map((p) => p[1]));
    const sx = (t) => ((t - t0) / Math.max(1e-9, t1 - t0)) * (r.width - 4) + 2;
    const sy = (v) => r.height - 14 - (v / top) * (r.height - 20);
    for (const [k, colour] of [[1, "#ff8a65"], [2, "#4fb3ff"]]) {
      g.strokeStyle = colour;
      g.beginPath();
      h.forEach((p, i) => (i ? g.lineTo(sx(p[0]), sy(p[k])) : g.moveTo(sx(p[0]), sy(p[k]))));
      g.stroke();
    }
    g.fillStyle = "#8896a3";
    g.font = "11px system-ui";
    g.fillText(`${top.toFixed(2)}`, 4, 10);
    g.fillText(`t ${t0.toFixed(0)}–${t1.toFixed(0)} s`, 4, r.height - 2);
  }
}
