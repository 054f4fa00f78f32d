// The experiments pages: the list and a form to start one
// (`#/experiments`), and one experiment (`#/experiments/ID`): its
// progress, a plot of a metric over its varied settings (a line with the
// spread across seeds over one setting, a heat map over two), the table
// of its grid points; a click on a point or a cell opens that grid
// point's first run as a session. Public API only (api.js).

import { ApiError } from "./api.js";
import { el } from "./dom.js";

const fmt = (x, digits = 3) => (x === null || x === undefined ? "–" : Number(x).toFixed(digits));
/** A setting's value as people read it: numbers to six significant digits (a range's steps carry float noise). */
const shown = (v) => (typeof v === "number" ? String(Number(v.toPrecision(6))) : String(v));
const METRICS = ["final_error_max", "final_error_rms", "peak_error_max", "settling_time", "min_clearance", "contacts", "control_effort", "path_length"];

export class ExperimentsPage {
  constructor(api, root, role, onAuth) {
    this.api = api;
    this.error = el("p", { class: "error" });
    this.body = el("tbody");
    root.append(
      el("h2", {}, "Experiments"),
      el("table", {}, el("thead", {}, el("tr", {}, ["id", "name", "status", "runs", "M vehicle-steps/s", "ETA s", ""].map((h) => el("th", {}, h)))), this.body),
      this.error,
      role !== "viewer" ? el("h2", {}, "New experiment") : null,
      role !== "viewer" ? this.form() : null,
    );
    this.onAuth = onAuth;
    this.timer = setInterval(() => this.refresh(), 1000);
    this.refresh();
  }

  close() {
    clearInterval(this.timer);
  }

  async refresh() {
    try {
      const list = await this.api.experiments();
      this.error.textContent = "";
      this.body.replaceChildren(...list.map((e) => el(
        "tr",
        { "data-experiment": e.id },
        el("td", { class: "num" }, el("a", { href: `#/experiments/${e.id}` }, e.id)),
        el("td", {}, e.name ?? ""),
        el("td", { class: `status-${e.status}` }, e.status),
        el("td", { class: "num" }, `${e.runs_done} / ${e.runs}`),
        el("td", { class: "num" }, fmt(e.vehicle_steps_per_second / 1e6, 1)),
        el("td", { class: "num" }, e.eta_s === undefined ? "–" : fmt(e.eta_s, 1)),
        el("td", {}, el("a", { href: `#/experiments/${e.id}` }, "view")),
      )));
    } catch (err) {
      if (err instanceof ApiError && err.status === 401) this.onAuth(err.message);
      this.error.textContent = err.message;
    }
  }

  form() {
    const preset = el("select", { name: "preset" });
    this.api.presets().then((ps) => preset.append(...ps.map((p) => el("option", { value: p.name, title: p.description }, p.name)))).catch(() => {});
    const input = (name, value, attrs = {}) => el("input", { name, value, ...attrs });
    const setting = (i, path, from, to, count) => [
      input(`path${i}`, path, { size: 22, placeholder: "params.gains.k_vl" }),
      input(`from${i}`, from, { type: "number", step: "any", size: 6 }),
      input(`to${i}`, to, { type: "number", step: "any", size: 6 }),
      input(`count${i}`, count, { type: "number", step: 1, min: 1, size: 4 }),
    ];
    const first = setting(1, "params.gains.k_vl", 0.005, 0.05, 5);
    const second = setting(2, "", "", "", "");
    const seeds = input("seeds", 5, { type: "number", step: 1, min: 1 });
    const until = input("until", "", { type: "number", step: "any", placeholder: "the preset's" });
    const message = el("span", { class: "error" });
    const submit = async (e) => {
      e.preventDefault();
      message.textContent = "";
      const vary = {};
      for (const [path, from, to, count] of [first, second]) {
        if (path.value.trim()) vary[path.value.trim()] = { from: Number(from.value), to: Number(to.value), count: Number(count.value) };
      }
      const body = { base: { preset: preset.value }, vary, seeds: Number(seeds.value) };
      if (until.value) body.until = Number(until.value);
      try {
        const x = await this.api.createExperiment(body);
        location.hash = `#/experiments/${x.id}`;
      } catch (err) {
        message.textContent = err.field ? `${err.field}: ${err.message}` : err.message;
      }
    };
    return el(
      "form",
      { class: "inline", id: "experiment-form", onsubmit: submit },
      el("label", {}, "preset", preset),
      el("label", {}, "vary", ...first),
      el("label", {}, "and", ...second),
      el("label", {}, "seeds", seeds),
      el("label", {}, "until s", until),
      el("button", { type: "submit" }, "Run"),
      message,
    );
  }
}

export class ExperimentView {
  constructor(api, id, root, role, onAuth) {
    this.api = api;
    this.id = id;
    this.role = role;
    this.onAuth = onAuth;
    this.metric = el("select", { name: "metric", onchange: () => this.draw() }, ...METRICS.map((m) => el("option", { value: m }, m)));
    this.progress = el("p", { id: "experiment-progress" });
    this.canvas = el("canvas", { id: "experiment-plot", width: 640, height: 360 });
    this.canvas.addEventListener("click", (e) => this.click(e));
    this.error = el("p", { class: "error" });
    this.groupsBody = el("tbody");
    this.groupsHead = el("thead");
    root.append(
      el("h2", {}, `Experiment ${id}`),
      this.progress,
      el("label", {}, "metric ", this.metric),
      el("div", {}, this.canvas),
      el("p", { class: "muted" }, role === "admin" ? "Click a point or a cell to open that setting's first run as a session." : ""),
      this.error,
      el("h2", {}, "Grid points"),
      el("table", { id: "experiment-groups" }, this.groupsHead, this.groupsBody),
    );
    this.hits = [];
    // For tests and the curious: the view, its points and cells.
    window.formationExperiment = this;
    this.refresh();
  }

  close() {
    clearTimeout(this.timer);
    this.closed = true;
  }

  async refresh() {
    try {
      const r = await this.api.experimentResults(this.id);
      this.results = r;
      const x = r.experiment;
      this.progress.textContent = `${x.status}: ${x.runs_done} of ${x.runs} runs, ${fmt(x.vehicle_steps_per_second / 1e6, 1)} M vehicle-steps/s` +
        (x.eta_s === undefined ? `, ${fmt(x.elapsed_s, 1)} s` : `, about ${fmt(x.eta_s, 0)} s left`);
      this.progress.dataset.status = x.status;
      this.draw();
      this.table();
      if (x.status === "running" && !this.closed) this.timer = setTimeout(() => this.refresh(), 500);
    } catch (err) {
      if (err instanceof ApiError && err.status === 401) this.onAuth(err.message);
      this.error.textContent = err.message;
    }
  }

  table() {
    const { experiment: x, groups } = this.results;
    this.groupsHead.replaceChildren(el("tr", {}, [...x.vary, "runs", `${this.metric.value} mean`, "std", "min", "max"].map((h) => el("th", {}, h))));
    this.groupsBody.replaceChildren(...groups.map((g) => {
      const s = g.metrics[this.metric.value];
      return el("tr", {}, ...x.vary.map((k) => el("td", { class: "num" }, shown(g.values[k]))), el("td", { class: "num" }, g.runs),
        el("td", { class: "num" }, fmt(s.mean, 4)), el("td", { class: "num" }, fmt(s.std, 4)), el("td", { class: "num" }, fmt(s.min, 4)), el("td", { class: "num" }, fmt(s.max, 4)));
    }));
  }

  /** The grid points' values of setting `k`, sorted and without repeats. */
  axis(k) {
    return [...new Set(this.results.groups.map((g) => g.values[k]))].sort((a, b) => a - b);
  }

  draw() {
    if (!this.results) return;
    const { experiment: x, groups } = this.results;
    const c = this.canvas.getContext("2d");
    const W = this.canvas.width, H = this.canvas.height, pad = 48;
    c.clearRect(0, 0, W, H);
    c.fillStyle = "#fff";
    c.fillRect(0, 0, W, H);
    this.hits = [];
    const metric = this.metric.value;
    const stat = (g, f) => g.metrics[metric]?.[f];
    const numeric = x.vary.filter((k) => groups.every((g) => typeof g.values[k] === "number"));
    c.fillStyle = "#333";
    c.font = "12px sans-serif";
    if (numeric.length >= 2) {
      // A heat map of the mean over the first two settings.
      const [a, b] = numeric, xs = this.axis(a), ys = this.axis(b);
      const means = groups.map((g) => stat(g, "mean")).filter((v) => v !== null && v !== undefined);
      const lo = Math.min(...means), hi = Math.max(...means);
      const cw = (W - 2 * pad) / xs.length, ch = (H - 2 * pad) / ys.length;
      for (const g of groups) {
        const i = xs.indexOf(g.values[a]), j = ys.indexOf(g.values[b]);
        const m = stat(g, "mean");
        const t = m === null || m === undefined || hi === lo ? 0.5 : (m - lo) / (hi - lo);
        c.fillStyle = `hsl(${240 - 240 * t}, 70%, 50%)`;
        const rx = pad + i * cw, ry = H - pad - (j + 1) * ch;
        c.fillRect(rx, ry, cw - 1, ch - 1);
        this.hits.push({ x0: rx, y0: ry, x1: rx + cw, y1: ry + ch, values: g.values });
      }
      c.fillStyle = "#333";
      xs.forEach((v, i) => c.fillText(shown(v), pad + i * cw + 2, H - pad + 14));
      ys.forEach((v, j) => c.fillText(shown(v), 2, H - pad - j * ch - ch / 2));
      c.fillText(`${a} →`, W / 2 - 40, H - 12);
      c.fillText(`${b} ↑`, 4, pad - 16);
      c.fillText(`${metric}: ${fmt(lo, 4)} (blue) to ${fmt(hi, 4)} (red)`, pad, 16);
      return;
    }
    // One setting: the mean over seeds, the band from smallest to largest.
    const key = numeric[0];
    const pts = groups.map((g) => ({ x: key ? g.values[key] : 0, g, mean: stat(g, "mean"), min: stat(g, "min"), max: stat(g, "max") }))
      .filter((p) => p.mean !== null && p.mean !== undefined).sort((p, q) => p.x - q.x);
    if (!pts.length) {
      c.fillText(`no values of ${metric} yet`, pad, H / 2);
      return;
    }
    const x0 = Math.min(...pts.map((p) => p.x)), x1 = Math.max(...pts.map((p) => p.x));
    const y0 = Math.min(...pts.map((p) => p.min)), y1 = Math.max(...pts.map((p) => p.max));
    const sx = (v) => pad + (x1 === x0 ? 0.5 : (v - x0) / (x1 - x0)) * (W - 2 * pad);
    const sy = (v) => H - pad - (y1 === y0 ? 0.5 : (v - y0) / (y1 - y0)) * (H - 2 * pad);
    c.fillStyle = "rgba(60, 120, 220, 0.2)";
    c.beginPath();
    pts.forEach((p, i) => (i ? c.lineTo(sx(p.x), sy(p.max)) : c.moveTo(sx(p.x), sy(p.max))));
    [...pts].reverse().forEach((p) => c.lineTo(sx(p.x), sy(p.min)));
    c.closePath();
    c.fill();
    c.strokeStyle = "rgb(40, 90, 200)";
    c.lineWidth = 2;
    c.beginPath();
    pts.forEach((p, i) => (i ? c.lineTo(sx(p.x), sy(p.mean)) : c.moveTo(sx(p.x), sy(p.mean))));
    c.stroke();
    c.fillStyle = "rgb(40, 90, 200)";
    for (const p of pts) {
      c.beginPath();
      c.arc(sx(p.x), sy(p.mean), 4, 0, 2 * Math.PI);
      c.fill();
      this.hits.push({ x0: sx(p.x) - 8, y0: sy(p.mean) - 8, x1: sx(p.x) + 8, y1: sy(p.mean) + 8, values: p.g.values });
    }
    c.fillStyle = "#333";
    c.fillText(shown(x0), pad - 8, H - pad + 16);
    c.fillText(shown(x1), W - pad - 24, H - pad + 16);
    c.fillText(shown(y1), 4, pad + 4);
    c.fillText(shown(y0), 4, H - pad);
    c.fillText(`${key ?? "seed"} →`, W / 2 - 40, H - 12);
    c.fillText(`${metric}: ${fmt(y0, 4)} to ${fmt(y1, 4)}; mean over seeds, band from smallest to largest`, pad, 16);
  }

  /** A click on a point or a cell: that grid point's first run, as a session. */
  async click(e) {
    if (this.role !== "admin" || !this.results) return;
    const r = this.canvas.getBoundingClientRect();
    const px = (e.clientX - r.left) * (this.canvas.width / r.width), py = (e.clientY - r.top) * (this.canvas.height / r.height);
    const hit = this.hits.find((h) => px >= h.x0 && px <= h.x1 && py >= h.y0 && py <= h.y1);
    if (!hit) return;
    const same = (run) => Object.entries(hit.values).every(([k, v]) => run.values[k] === v);
    const run = this.results.runs.find(same);
    if (!run) return;
    try {
      const s = await this.api.runSession(this.id, run.run);
      location.hash = `#/sessions/${s.id}`;
    } catch (err) {
      this.error.textContent = err.field ? `${err.field}: ${err.message}` : err.message;
    }
  }
}
