// A session's view: the formation drawn on a canvas at the display's
// frame rate, interpolating between the states streamed over our
// WebSocket, with the leader, its path and target, the obstacles, the
// neighbour links and short trails; pan, zoom and follow; a click sends
// the leader there; pause, resume and step; the formation error plotted.

import { el } from "./dom.js";

const TRAIL = 40;
/** Vehicles beyond which trails are not drawn. */
const TRAILS_UP_TO = 300;
/** Per-vehicle errors are kept for a minute up to this many vehicles (12 MB). */
const ERRORS_UP_TO = 2000;
/** Steps of the error colour scale. */
const COLOURS = 16;

/** The colour of a vehicle by its formation error: green at 0, red from 5 units. */
function errorColour(e) {
  const t = Math.max(0, Math.min(1, (e ?? 0) / 5));
  const r = Math.round(80 + 175 * t), g = Math.round(210 - 140 * t), b = Math.round(120 - 60 * t);
  return `rgb(${r},${g},${b})`;
}

const lerp = (a, b, t) => a + (b - a) * t;

/** A plot's canvas sized to its box and cleared, with the history it
 * shows and its time span; null while there is too little to plot. */
function clearPlot(c, h) {
  const dpr = window.devicePixelRatio || 1;
  const r = c.getBoundingClientRect();
  if (c.width !== Math.round(r.width * dpr)) {
    c.width = Math.round(r.width * dpr);
    c.height = Math.round(r.height * dpr);
  }
  const g = c.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.clearRect(0, 0, r.width, r.height);
  if (h.length < 2) return null;
  return { g, r, h, t0: h[0][0], t1: h.at(-1)[0] };
}

/** Obstacle `o` moved by (dx, dy), for drawing it while it is dragged. */
function moved(o, dx, dy) {
  const p = (q) => ({ x: q.x + dx, y: q.y + dy });
  return o.center ? { ...o, center: p(o.center) } : { ...o, vertices: o.vertices.map(p) };
}

function insidePolygon(x, y, vs) {
  let inside = false;
  for (let i = 0, j = vs.length - 1; i < vs.length; j = i++) {
    const a = vs[i], b = vs[j];
    if (a.y > y !== b.y > y && x < ((b.x - a.x) * (y - a.y)) / (b.y - a.y) + a.x) inside = !inside;
  }
  return inside;
}

function segmentDistance(x, y, a, b) {
  const dx = b.x - a.x, dy = b.y - a.y;
  const t = Math.max(0, Math.min(1, ((x - a.x) * dx + (y - a.y) * dy) / Math.max(1e-12, dx * dx + dy * dy)));
  return Math.hypot(x - (a.x + t * dx), y - (a.y + t * dy));
}
const lerpAngle = (a, b, t) => {
  let d = b - a;
  while (d > Math.PI) d -= 2 * Math.PI;
  while (d < -Math.PI) d += 2 * Math.PI;
  return a + d * t;
};

/** What a role may do in the view. */
const MAY_STEER = new Set(["operator", "admin"]);

export class SessionView {
  constructor(api, id, root, { onAuth, role = "admin" } = {}) {
    this.api = api;
    this.id = id;
    this.onAuth = onAuth;
    this.role = role;
    this.places = [];
    this.flashes = [];
    this.hover = null;
    this.pad = null;
    this.obstacles = new Map();
    this.links = [];
    this.bodyRadius = 0.5;
    this.prev = null;
    this.cur = null;
    this.trails = [];
    this.history = [];
    this.view = { cx: 0, cy: 0, scale: 10, fitted: false };
    // Centred on the leader until the user pans away.
    this.follow = el("input", { type: "checkbox", class: "follow", checked: true });
    this.canvas = el("canvas", { class: "scene" });
    this.plot = el("canvas", { class: "plot" });
    this.plot2 = el("canvas", { class: "plot" });
    this.info = el("div", { class: "muted" }, "connecting…");
    this.message = el("div", { class: "error" });
    this.pauseButton = el("button", { class: "pause", onclick: () => this.command({ type: this.paused ? "resume" : "pause" }) }, "pause");
    this.stepButton = el("button", { class: "step", onclick: () => this.step() }, "step");
    this.toolButtons = Object.fromEntries(
      [["pointer", "steer"], ["rectangle", "rectangle"], ["circle", "circle"], ["polygon", "polygon"], ["path", "path"]].map(([tool, label]) => [
        tool,
        el("button", { class: `tool tool-${tool}`, onclick: () => this.setTool(tool) }, label),
      ]),
    );
    this.deleteButton = el("button", { class: "delete-obstacle", disabled: true, onclick: () => this.removeSelected() }, "delete obstacle");
    this.loopPath = el("input", { type: "checkbox", class: "loop-path", checked: true });
    this.settings = el("div", { class: "settings" });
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
            { class: "steer", hidden: !MAY_STEER.has(role) },
            el("h3", {}, "Steer"),
            el("div", { class: "row" }, this.pauseButton, this.stepButton, el("label", {}, this.follow, " follow the leader")),
            el("div", { class: "row" }, ...Object.values(this.toolButtons), this.deleteButton),
            el("label", { class: "muted" }, this.loopPath, " paths loop"),
            el(
              "p",
              { class: "muted" },
              "Steer: click to send the leader there, drag it, or drive it with the arrow keys or WASD (it stops when you let go). ",
              "Drag an obstacle to move it; click one and press Delete. Rectangle and circle: drag to draw. Polygon and path: click the points, double-click or Enter to finish. Drag the ground to pan, wheel to zoom.",
            ),
            this.message,
          ),
          el("section", { class: "settings-section", hidden: !MAY_STEER.has(role) }, el("h3", {}, "Settings"), this.settings),
          MAY_STEER.has(role) ? null : el("section", { class: "watching" }, el("p", { class: "muted" }, `Your token's role is ${role}: you can watch; steering needs operator.`)),
          el("section", {}, el("h3", {}, "Formation error ", el("span", { class: "c-max" }, "max"), ", ", el("span", { class: "c-rms" }, "rms"), ", ", el("span", { class: "c-hover" }, "the hovered vehicle")), this.plot),
          el(
            "section",
            {},
            el("h3", {}, "Clearance ", el("span", { class: "c-clear" }, "smallest"), ", ", el("span", { class: "c-contacts" }, "contacts")),
            this.plot2,
            el("button", { class: "csv", onclick: () => this.downloadCsv() }, "download CSV"),
          ),
        ),
      ),
    );
    this.bindInput();
    this.setTool("pointer");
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
    clearInterval(this.driving);
    window.removeEventListener("keydown", this.onKey);
    window.removeEventListener("keyup", this.onKey);
    window.removeEventListener("blur", this.onBlur);
    document.removeEventListener("visibilitychange", this.onBlur);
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
    this.places = d.places ?? [];
    this.sensingRange = d.gains.sensing_range;
    this.leader = d.leader;
    this.buildSettings(d);
    this.updateButtons();
  }

  /** The gains as sliders with their values, the rotation as a switch,
   * the rate and real-time factor as numbers; each sends an `update` and
   * shows the server's error beside itself when refused. */
  buildSettings(d) {
    this.controls = {};
    const row = (label, input, key) => {
      const error = el("div", { class: "error" });
      this.controls[key] = { input, error };
      return el("div", { class: "setting", "data-setting": key }, el("label", {}, label, input), error);
    };
    const send = async (key, patch) => {
      const { error } = this.controls[key];
      error.textContent = "";
      try {
        await this.stream.send({ type: "update", patch });
      } catch (err) {
        error.textContent = err.field ? `${err.field}: ${err.message}` : err.message;
      }
    };
    const rows = [];
    for (const [key, value] of Object.entries(d.gains)) {
      if (typeof value === "boolean") {
        const input = el("input", { type: "checkbox", checked: value, onchange: (e) => send(key, { gains: { [key]: e.target.checked } }) });
        rows.push(row(`${key} `, input, key));
        continue;
      }
      const max = Math.max(value * 4, 1e-3);
      const number = el("input", { type: "number", value, step: "any" });
      const slider = el("input", { type: "range", min: 0, max, step: max / 1000, value });
      slider.addEventListener("input", () => (number.value = slider.value));
      slider.addEventListener("change", () => send(key, { gains: { [key]: Number(slider.value) } }));
      number.addEventListener("change", () => send(key, { gains: { [key]: Number(number.value) } }));
      const both = el("span", { class: "row" }, slider, number);
      rows.push(row(`${key} `, both, key));
      this.controls[key].slider = slider;
      this.controls[key].number = number;
    }
    for (const key of ["rate_hz", "real_time_factor"]) {
      const input = el("input", { type: "number", step: "any", value: d.session[key], onchange: (e) => send(key, { [key]: Number(e.target.value) }) });
      rows.push(row(`${key} `, input, key));
      this.controls[key].number = input;
    }
    this.settings.replaceChildren(...rows);
  }

  /** Settings changed by anyone: the controls follow. */
  settingsChanged(patch) {
    for (const [key, value] of Object.entries(patch.gains ?? {})) {
      const c = this.controls?.[key];
      if (!c || value === null) continue;
      if (typeof value === "boolean") c.input.checked = value;
      else {
        if (c.slider && value > Number(c.slider.max)) c.slider.max = value * 2;
        if (c.slider) c.slider.value = value;
        if (c.number && document.activeElement !== c.number) c.number.value = value;
      }
    }
    for (const key of ["rate_hz", "real_time_factor"]) {
      const c = this.controls?.[key];
      if (c && patch[key] !== undefined && patch[key] !== null && document.activeElement !== c.number) c.number.value = patch[key];
    }
  }

  state(s) {
    const now = performance.now();
    this.prev = this.cur;
    this.cur = { ...s, at: now };
    this.leader = s.leader;
    this.paused = s.paused;
    // Trails are kept (and drawn) for up to TRAILS_UP_TO vehicles.
    if (s.vehicles.length > TRAILS_UP_TO) this.trails = [];
    else {
      if (this.trails.length !== s.vehicles.length) this.trails = s.vehicles.map(() => []);
      s.vehicles.forEach((v, i) => {
        const t = this.trails[i];
        t.push([v.x, v.y]);
        if (t.length > TRAIL) t.shift();
      });
    }
    // Each vehicle's error too, for the plot of the hovered one: all of
    // them up to ERRORS_UP_TO vehicles, else the hovered one's alone.
    const errors = s.vehicles.length <= ERRORS_UP_TO
      ? Float32Array.from(s.vehicles, (v) => v.error)
      : this.hover !== null && s.vehicles[this.hover] ? { vehicle: this.hover, error: s.vehicles[this.hover].error } : null;
    this.history.push([s.sim_time, s.metrics.formation_error_max, s.metrics.formation_error_rms, s.metrics.min_clearance ?? null, s.metrics.contacts, errors]);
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
      case "settings":
        this.settingsChanged(ev.patch ?? {});
        if (ev.patch?.gains?.sensing_range) this.sensingRange = ev.patch.gains.sensing_range;
        break;
      case "contact":
      case "vehicle_faulted":
        this.flashes.push({ vehicle: ev.vehicle, kind: ev.kind, until: performance.now() + 1200 });
        if (this.flashes.length > 200) this.flashes.shift();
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
    const r = this.rect ?? this.canvas.getBoundingClientRect();
    return [r.width / 2 + (x - this.view.cx) * this.view.scale, r.height / 2 - (y - this.view.cy) * this.view.scale];
  }

  toWorld(px, py) {
    const r = this.rect ?? this.canvas.getBoundingClientRect();
    return [this.view.cx + (px - r.width / 2) / this.view.scale, this.view.cy - (py - r.height / 2) / this.view.scale];
  }

  /** Which obstacle is under world point (x, y), if any. */
  obstacleAt(x, y) {
    const tolerance = 6 / this.view.scale;
    for (const o of [...this.obstacles.values()].reverse()) {
      if (o.type === "circle") {
        if (Math.hypot(x - o.center.x, y - o.center.y) <= o.radius + tolerance) return o;
      } else if (o.type === "rectangle") {
        const c = Math.cos(-(o.angle ?? 0)), s = Math.sin(-(o.angle ?? 0));
        const dx = x - o.center.x, dy = y - o.center.y;
        const lx = c * dx - s * dy, ly = s * dx + c * dy;
        if (Math.abs(lx) <= o.half_extents.x + tolerance && Math.abs(ly) <= o.half_extents.y + tolerance) return o;
      } else if (o.type === "polygon" && insidePolygon(x, y, o.vertices)) {
        return o;
      } else if (o.vertices?.some((p, i) => i > 0 && segmentDistance(x, y, o.vertices[i - 1], p) <= tolerance)) {
        return o;
      }
    }
    return null;
  }

  /** The vehicle drawn under canvas point (px, py), if any. */
  vehicleAt(px, py) {
    const vs = this.cur?.vehicles ?? [];
    let best = null, bestD = Math.max(8, this.bodyRadius * this.view.scale + 3);
    vs.forEach((v, i) => {
      const [x, y] = this.toScreen(v.x, v.y);
      const d = Math.hypot(px - x, py - y);
      if (d < bestD) [best, bestD] = [i, d];
    });
    return best;
  }

  nearLeader(px, py) {
    if (!this.leader) return false;
    const [lx, ly] = this.toScreen(this.leader.position.x, this.leader.position.y);
    return Math.hypot(px - lx, py - ly) <= 12;
  }

  setTool(tool) {
    this.tool = tool;
    this.preview = null;
    for (const [name, b] of Object.entries(this.toolButtons)) b.classList.toggle("active", name === tool);
    this.canvas.style.cursor = tool === "pointer" ? "crosshair" : "copy";
  }

  bindInput() {
    let drag = null;
    const world = (e) => this.toWorld(e.offsetX, e.offsetY);
    this.canvas.addEventListener("pointerdown", (e) => {
      this.canvas.setPointerCapture(e.pointerId);
      const [x, y] = world(e);
      if (!MAY_STEER.has(this.role)) {
        drag = { kind: "pan", px: e.offsetX, py: e.offsetY, cx: this.view.cx, cy: this.view.cy, moved: true };
        return;
      }
      if (this.tool === "circle" || this.tool === "rectangle") {
        drag = { kind: "draw", x, y };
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
        drag = { kind: "leader", sent: 0 };
        return;
      }
      const o = this.obstacleAt(x, y);
      this.selected = o?.id ?? null;
      this.deleteButton.disabled = this.selected === null;
      if (o) {
        drag = { kind: "obstacle", id: o.id, x, y, dx: 0, dy: 0 };
        return;
      }
      drag = { kind: "pan", px: e.offsetX, py: e.offsetY, cx: this.view.cx, cy: this.view.cy, moved: false };
    });
    this.canvas.addEventListener("pointermove", (e) => {
      const [x, y] = world(e);
      this.pointer = [x, y];
      this.hover = this.vehicleAt(e.offsetX, e.offsetY);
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
    });
    this.canvas.addEventListener("pointerup", (e) => {
      const d = drag;
      drag = null;
      if (!d) return;
      const [x, y] = world(e);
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
    });
    this.canvas.addEventListener("dblclick", () => this.finishPoints());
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
    this.keys = new Set();
    this.onKey = (e) => this.key(e);
    window.addEventListener("keydown", this.onKey);
    window.addEventListener("keyup", this.onKey);
    // The dead-man: no keys held once the page loses focus.
    this.onBlur = () => this.keys.size && (this.keys.clear(), this.drive());
    window.addEventListener("blur", this.onBlur);
    document.addEventListener("visibilitychange", this.onBlur);
  }

  goTo(x, y) {
    return this.command({ type: "set_leader", leader: { mode: "go_to", target: { x, y } } });
  }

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
  }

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
  }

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
  }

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
  }

  removeSelected() {
    const id = this.selected;
    this.selected = null;
    this.deleteButton.disabled = true;
    return this.command({ type: "remove_obstacle", id });
  }

  /** The vehicles as they are drawn now: between the last two states. */
  vehiclesNow(now) {
    if (!this.cur) return [];
    if (!this.prev || this.prev.vehicles.length !== this.cur.vehicles.length) return this.cur.vehicles;
    const span = Math.max(1, this.cur.at - this.prev.at);
    // (A frame may start before the state that arrived in it: t < 0.)
    const t = Math.max(0, Math.min(1, (now - this.cur.at) / span));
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
    // Measured once a frame; every point of the frame is placed with it.
    const r = c.getBoundingClientRect();
    this.rect = r;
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
    this.pollGamepad();
    this.drawGrid(g, r);
    for (const o of this.obstacles.values()) {
      const d = this.dragging?.id === o.id ? this.dragging : null;
      this.drawObstacle(g, d ? moved(o, d.dx, d.dy) : o, o.id === this.selected);
    }
    this.drawPreview(g);
    // The leader as this frame drew it (for tests: states arrive between frames).
    this.drawnLeader = this.leader ? { ...this.leader.position } : null;
    this.drawLeader(g);
    const vehicles = this.vehiclesNow(now);
    g.strokeStyle = "rgba(120,150,180,0.35)";
    g.lineWidth = 1;
    g.beginPath();
    for (const [a, b] of this.links) {
      const va = vehicles[a], vb = vehicles[b];
      if (!va || !vb) continue;
      g.moveTo(...this.toScreen(va.handle.x, va.handle.y));
      g.lineTo(...this.toScreen(vb.handle.x, vb.handle.y));
    }
    g.stroke();
    // Trails, one path for all (left out past TRAILS_UP_TO vehicles).
    if (this.trails.length) {
      g.strokeStyle = "rgba(200,200,200,0.18)";
      g.beginPath();
      for (const t of this.trails) {
        if (t.length < 2) continue;
        g.moveTo(...this.toScreen(...t[0]));
        for (const p of t) g.lineTo(...this.toScreen(...p));
      }
      g.stroke();
    }
    const radius = Math.max(2, this.bodyRadius * this.view.scale);
    // Each vehicle's place in the formation, as a ghost.
    if (this.leader && this.places.length === vehicles.length) {
      g.strokeStyle = "rgba(180,190,200,0.35)";
      const ghosts = new Path2D(), r = Math.max(2, radius * 0.6);
      for (const p of this.places) {
        const [x, y] = this.toScreen(this.leader.position.x + p.x, this.leader.position.y + p.y);
        ghosts.moveTo(x + r, y);
        ghosts.arc(x, y, r, 0, 2 * Math.PI);
      }
      g.stroke(ghosts);
    }
    // The bodies, one path per colour (the error in COLOURS steps), and
    // the headings to the handle points, one path for all.
    const bodies = Array.from({ length: COLOURS + 1 }, () => new Path2D());
    const headings = new Path2D();
    for (const v of vehicles) {
      const [x, y] = this.toScreen(v.x, v.y);
      const k = v.status === "ok" ? Math.min(COLOURS - 1, Math.floor((Math.max(0, v.error ?? 0) / 5) * COLOURS)) : COLOURS;
      bodies[k].moveTo(x + radius, y);
      bodies[k].arc(x, y, radius, 0, 2 * Math.PI);
      const [hx, hy] = this.toScreen(v.handle.x, v.handle.y);
      headings.moveTo(x, y);
      headings.lineTo(hx, hy);
      headings.rect(hx - 1.5, hy - 1.5, 3, 3);
    }
    bodies.forEach((path, k) => {
      g.fillStyle = k === COLOURS ? "#ff4040" : errorColour(((k + 0.5) / COLOURS) * 5);
      g.fill(path);
    });
    g.strokeStyle = "#e8eef4";
    g.stroke(headings);
    // Contacts and faults flash where they happen.
    this.flashes = this.flashes.filter((f) => f.until > now);
    for (const f of this.flashes) {
      const v = vehicles[f.vehicle];
      if (!v) continue;
      const [x, y] = this.toScreen(v.x, v.y);
      const life = (f.until - now) / 1200;
      g.strokeStyle = f.kind === "vehicle_faulted" ? `rgba(255,64,64,${life})` : `rgba(255,210,80,${life})`;
      g.lineWidth = 2;
      g.beginPath();
      g.arc(x, y, radius + 6 + 14 * (1 - life), 0, 2 * Math.PI);
      g.stroke();
      g.lineWidth = 1;
    }
    if (this.hover !== null && vehicles[this.hover]) this.drawHover(g, vehicles[this.hover]);
    this.drawn = { vehicles: vehicles.length, tick: this.cur?.tick ?? null, at: now, places: this.places.length };
    this.drawnVehicles = vehicles;
    // The two states it was drawn between.
    this.drawnFrom = [this.prev, this.cur];
    this.drawPlot();
    this.drawPlot2();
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

  /** The hovered vehicle: its sensing range and its numbers. */
  drawHover(g, v) {
    const [hx, hy] = this.toScreen(v.handle.x, v.handle.y);
    if (this.sensingRange) {
      g.strokeStyle = "rgba(79,179,255,0.45)";
      g.setLineDash([3, 3]);
      g.beginPath();
      g.arc(hx, hy, this.sensingRange * this.view.scale, 0, 2 * Math.PI);
      g.stroke();
      g.setLineDash([]);
    }
    const text = `vehicle ${this.hover} · error ${v.error.toFixed(3)} · clearance ${v.clearance === undefined || v.clearance === null ? "–" : v.clearance.toFixed(2)}`;
    g.font = "12px system-ui";
    const w = g.measureText(text).width + 10;
    g.fillStyle = "rgba(16,20,24,0.9)";
    g.fillRect(hx + 10, hy - 24, w, 18);
    g.fillStyle = "#dde4ea";
    g.fillText(text, hx + 15, hy - 11);
  }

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
  }

  /** What the plots show, as CSV. */
  downloadCsv() {
    const rows = [["sim_time", "formation_error_max", "formation_error_rms", "min_clearance", "contacts"], ...this.history.map((r) => r.slice(0, 5).map((x) => (x === null ? "" : x)))];
    const blob = new Blob([rows.map((r) => r.join(",")).join("\n") + "\n"], { type: "text/csv" });
    const a = el("a", { href: URL.createObjectURL(blob), download: `session-${this.id}-metrics.csv` });
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(a.href), 1000);
  }

  drawPlot2() {
    const plot = clearPlot(this.plot2, this.history);
    if (!plot) return;
    const { g, r, h, t0, t1 } = plot;
    const sx = (t) => ((t - t0) / Math.max(1e-9, t1 - t0)) * (r.width - 4) + 2;
    const clear = h.filter((p) => p[3] !== null);
    const top = Math.max(1e-9, ...clear.map((p) => p[3]));
    const topContacts = Math.max(1, ...h.map((p) => p[4]));
    const line = (points, k, scale, colour) => {
      g.strokeStyle = colour;
      g.beginPath();
      points.forEach((p, i) => (i ? g.lineTo(sx(p[0]), r.height - 14 - (p[k] / scale) * (r.height - 20)) : g.moveTo(sx(p[0]), r.height - 14 - (p[k] / scale) * (r.height - 20))));
      g.stroke();
    };
    if (clear.length > 1) line(clear, 3, top, "#6bd68a");
    line(h, 4, topContacts, "#f0c060");
    g.fillStyle = "#8896a3";
    g.font = "11px system-ui";
    g.fillText(`${clear.length ? top.toFixed(2) : "nothing in range"} · contacts ${h.at(-1)[4]}`, 4, 10);
  }

  drawPreview(g) {
    const p = this.preview;
    if (!p) return;
    g.strokeStyle = "#4fb3ff";
    g.setLineDash([4, 3]);
    g.beginPath();
    if (p.type === "circle") {
      const [x, y] = this.toScreen(...p.from);
      g.arc(x, y, Math.hypot(p.to[0] - p.from[0], p.to[1] - p.from[1]) * this.view.scale, 0, 2 * Math.PI);
    } else if (p.type === "rectangle") {
      const [x0, y0] = this.toScreen(...p.from), [x1, y1] = this.toScreen(...p.to);
      g.rect(Math.min(x0, x1), Math.min(y0, y1), Math.abs(x1 - x0), Math.abs(y1 - y0));
    } else if (p.points) {
      p.points.forEach((q, i) => (i ? g.lineTo(...this.toScreen(...q)) : g.moveTo(...this.toScreen(...q))));
      if (this.pointer) g.lineTo(...this.toScreen(...this.pointer));
    }
    g.stroke();
    g.setLineDash([]);
  }

  drawObstacle(g, o, selected = false) {
    g.fillStyle = selected ? "rgba(200,150,100,0.75)" : "rgba(160,120,90,0.55)";
    g.strokeStyle = selected ? "#ffd080" : "#c89a70";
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
    const plot = clearPlot(this.plot, this.history);
    if (!plot) return;
    const { g, r, h, t0, t1 } = plot;
    const top = Math.max(1e-9, ...h.map((p) => p[1]));
    const sx = (t) => ((t - t0) / Math.max(1e-9, t1 - t0)) * (r.width - 4) + 2;
    const sy = (v) => r.height - 14 - (v / top) * (r.height - 20);
    for (const [k, colour] of [[1, "#ff8a65"], [2, "#4fb3ff"]]) {
      g.strokeStyle = colour;
      g.beginPath();
      h.forEach((p, i) => (i ? g.lineTo(sx(p[0]), sy(p[k])) : g.moveTo(sx(p[0]), sy(p[k]))));
      g.stroke();
    }
    // The hovered vehicle's own error, over what is kept of it.
    const k = this.hover;
    const mine = k === null ? [] : h.map((p) => [p[0], p[5] instanceof Float32Array ? p[5][k] : p[5]?.vehicle === k ? p[5].error : null]).filter((p) => p[1] !== null && p[1] !== undefined);
    if (mine.length > 1) {
      g.strokeStyle = "#f4f4a0";
      g.beginPath();
      mine.forEach((p, i) => (i ? g.lineTo(sx(p[0]), sy(Math.min(p[1], top))) : g.moveTo(sx(p[0]), sy(Math.min(p[1], top)))));
      g.stroke();
    }
    this.plotted = { vehicle: mine.length > 1 ? k : null, points: h.length };
    g.fillStyle = "#8896a3";
    g.font = "11px system-ui";
    g.fillText(`${top.toFixed(2)}${mine.length > 1 ? ` · vehicle ${k} (yellow) ${mine.at(-1)[1].toFixed(3)}` : ""}`, 4, 10);
    g.fillText(`t ${t0.toFixed(0)}–${t1.toFixed(0)} s`, 4, r.height - 2);
  }
}
