// The view's camera: where the world is on the canvas (fitted, panned,
// zoomed), and what is under a point of it.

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

export const camera = {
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
  },

  /** World to canvas pixels (CSS pixels), y up. */
  toScreen(x, y) {
    const r = this.rect ?? this.canvas.getBoundingClientRect();
    return [r.width / 2 + (x - this.view.cx) * this.view.scale, r.height / 2 - (y - this.view.cy) * this.view.scale];
  },

  toWorld(px, py) {
    const r = this.rect ?? this.canvas.getBoundingClientRect();
    return [this.view.cx + (px - r.width / 2) / this.view.scale, this.view.cy - (py - r.height / 2) / this.view.scale];
  },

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
  },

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
  },

  nearLeader(px, py) {
    if (!this.leader) return false;
    const [lx, ly] = this.toScreen(this.leader.position.x, this.leader.position.y);
    return Math.hypot(px - lx, py - ly) <= 12;
  },
};
