// The view's plots of the formation error and the clearance, and their
// history as CSV.

import { el } from "./dom.js";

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

export const plots = {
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
    this.plotOther(g, sx, sy, top);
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
  },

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
  },

  /** What the plots show, as CSV. */
  downloadCsv() {
    const rows = [["sim_time", "formation_error_max", "formation_error_rms", "min_clearance", "contacts"], ...this.history.map((r) => r.slice(0, 5).map((x) => (x === null ? "" : x)))];
    const blob = new Blob([rows.map((r) => r.join(",")).join("\n") + "\n"], { type: "text/csv" });
    const a = el("a", { href: URL.createObjectURL(blob), download: `session-${this.id}-metrics.csv` });
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(a.href), 1000);
  },
};
