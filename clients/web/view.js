// A session's view: the formation drawn on a canvas at the display's
// frame rate, interpolating between the states streamed over our
// WebSocket, with the leader, its path and target, the obstacles, the
// neighbour links (and their states while modelled) and short trails; pan, zoom and follow; a click sends
// the leader there; pause, resume and step; the formation error plotted.

import { el } from "./dom.js";
import { camera } from "./view-camera.js";
import { compare } from "./view-compare.js";
import { drawing } from "./view-drawing.js";
import { input, MAY_STEER } from "./view-input.js";
import { models } from "./view-models.js";
import { plots } from "./view-plots.js";
import { settings } from "./view-settings.js";
import { timeline } from "./view-timeline.js";

const TRAIL = 40;
/** Vehicles beyond which trails are not drawn. */
const TRAILS_UP_TO = 300;
/** Per-vehicle errors are kept for a minute up to this many vehicles (12 MB). */
const ERRORS_UP_TO = 2000;

export class SessionView {
  constructor(api, id, root, { onAuth, role = "admin", compact = false, compareWith = null } = {}) {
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
        el("div", { class: "stage" }, this.canvas, this.buildTimeline()),
        el(
          "div",
          { class: "side" },
          el("section", {}, el("h3", {}, `Session ${id}`, compareWith !== null ? el("span", { class: "c-other" }, ` against ${compareWith} (dashed)`) : null), this.info),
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
    // A preview (the sessions page's): the scene alone.
    if (compact) root.lastElementChild.classList.add("compact");
    this.bindInput();
    this.setTool("pointer");
    this.stream = api.stream(id, {
      onDescription: (d) => this.describe(d),
      onState: (s) => this.state(s),
      onEvent: (e) => this.event(e),
      onStatus: (s, detail) => this.connection(s, detail),
    });
    if (compareWith !== null) this.startCompare(compareWith);
    this.frame = requestAnimationFrame((t) => this.draw(t));
    // What the tests read: the last drawn scene, in world and screen terms
    // (a full view's, not a preview's).
    if (!compact) window.formationView = this;
  }

  close() {
    cancelAnimationFrame(this.frame);
    clearInterval(this.driving);
    this.closeTimeline();
    this.closeCompare();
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
    // A paused session sends no state until it changes: read the one it has.
    if (!this.cur) this.api.state(this.id).then((st) => { if (!this.cur) this.state(st); }).catch(() => {});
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
      case "seeked":
        // The session went back: its obstacles are those of then, and
        // what was drawn after it is of a course that no longer is.
        this.obstacles = new Map(ev.obstacles.map((o) => [o.id, o]));
        this.trails = [];
        this.history = this.history.filter((h) => h[0] <= e.sim_time);
        this.prev = null;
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
}

Object.assign(SessionView.prototype, camera, input, settings, models, drawing, plots, timeline, compare);
