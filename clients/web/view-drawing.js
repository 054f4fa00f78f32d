// The view's drawing: every frame, the scene between the last two states.

/** Steps of the error colour scale. */
const COLOURS = 16;

/** Shape error (units) at which a vehicle is drawn red. */
const RED_AT = 2.5;

/** A failing vehicle's colour, by its status. */
const FAILING = [["stopped", "#8d96a0"], ["drifting", "#c58cff"], ["silent", "#4a6b8a"]];

/** The colour of a vehicle by its error: green at 0, red from RED_AT units. */
function errorColour(e) {
  const t = Math.max(0, Math.min(1, (e ?? 0) / RED_AT));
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

/**
 * Each vehicle's error with the formation's common offset taken out: how
 * far it is from its place in the shape, wherever the shape is. A
 * formation that trails its moving leader as a whole (the demo's steady
 * lag) is whole, and green; one that is bent or broken is not. Without
 * the places (before the description), null: the plain error then.
 */
function shapeErrors(vehicles, leader, places) {
  if (!leader || !places || places.length !== vehicles.length || !vehicles.length) return null;
  const ex = vehicles.map((v, i) => v.handle.x - (leader.position.x + places[i].x));
  const ey = vehicles.map((v, i) => v.handle.y - (leader.position.y + places[i].y));
  const mx = ex.reduce((a, b) => a + b, 0) / ex.length, my = ey.reduce((a, b) => a + b, 0) / ey.length;
  return ex.map((x, i) => Math.hypot(x - mx, ey[i] - my));
}

/** Obstacle `o` moved by (dx, dy), for drawing it while it is dragged. */
export function moved(o, dx, dy) {
  const p = (q) => ({ x: q.x + dx, y: q.y + dy });
  return o.center ? { ...o, center: p(o.center) } : { ...o, vertices: o.vertices.map(p) };
}

export const drawing = {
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
  },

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
    // A past state from the timeline, drawn in place of the live one.
    const past = this.past;
    const leader = past ? past.leader : this.leader;
    if (this.follow.checked && leader) {
      this.view.cx = leader.position.x;
      this.view.cy = leader.position.y;
    }
    this.pollGamepad();
    this.drawGrid(g, r);
    for (const o of (past ? this.pastObstacles : this.obstacles).values()) {
      const d = this.dragging?.id === o.id ? this.dragging : null;
      this.drawObstacle(g, d ? moved(o, d.dx, d.dy) : o, o.id === this.selected);
    }
    this.drawPreview(g);
    // The leader as this frame drew it (for tests: states arrive between frames).
    this.drawnLeader = leader ? { ...leader.position } : null;
    const live = this.leader;
    this.leader = leader;
    this.drawLeader(g);
    this.leader = live;
    const vehicles = past ? past.vehicles : this.vehiclesNow(now);
    this.shape = shapeErrors(vehicles, leader, this.places);
    this.drawLinks(g, vehicles, (past ?? this.cur)?.links, leader);
    this.drawTrails(g);
    const radius = Math.max(2, this.bodyRadius * this.view.scale);
    this.drawPlaces(g, vehicles, radius);
    this.drawVehicles(g, vehicles, radius);
    this.drawGhosts(g, radius);
    this.drawFlashes(g, vehicles, radius, now);
    if (this.hover !== null && vehicles[this.hover]) this.drawHover(g, vehicles[this.hover]);
    this.drawn = { vehicles: vehicles.length, tick: (past ?? this.cur)?.tick ?? null, at: now, places: this.places.length, past: !!past };
    this.drawnVehicles = vehicles;
    // The two states it was drawn between.
    this.drawnFrom = [this.prev, this.cur];
    this.drawPlot();
    this.drawPlot2();
  },

  /** The neighbour links, between handle points. While links are
   * modelled, from the state: an `up` one solid, a `lost` one (its holder
   * acts on an older value than was sent: stale) dashed, a `down` one not
   * drawn; the leader's links only while lost, dashed from the leader. */
  drawLinks(g, vehicles, links, leader) {
    const solid = new Path2D(), dashed = new Path2D();
    const add = (path, a, b) => {
      path.moveTo(...this.toScreen(a.x, a.y));
      path.lineTo(...this.toScreen(b.x, b.y));
    };
    if (!links) {
      for (const [a, b] of this.links) if (vehicles[a] && vehicles[b]) add(solid, vehicles[a].handle, vehicles[b].handle);
    } else {
      for (const l of links) {
        const to = vehicles[l.to];
        if (!to || l.state === "down") continue;
        if (l.from === null) {
          if (l.state === "lost" && leader) add(dashed, leader.position, to.handle);
        } else if (vehicles[l.from]) add(l.state === "lost" ? dashed : solid, vehicles[l.from].handle, to.handle);
      }
    }
    g.lineWidth = 1;
    g.strokeStyle = "rgba(120,150,180,0.35)";
    g.stroke(solid);
    g.strokeStyle = "rgba(255,160,60,0.7)";
    g.setLineDash([4, 4]);
    g.stroke(dashed);
    g.setLineDash([]);
    this.drawnLinks = links ? { up: links.filter((l) => l.state === "up").length, lost: links.filter((l) => l.state === "lost").length, down: links.filter((l) => l.state === "down").length } : null;
  },

  /** Trails, one path for all (left out past TRAILS_UP_TO vehicles). */
  drawTrails(g) {
    if (!this.trails.length) return;
    g.strokeStyle = "rgba(200,200,200,0.18)";
    g.beginPath();
    for (const t of this.trails) {
      if (t.length < 2) continue;
      g.moveTo(...this.toScreen(...t[0]));
      for (const p of t) g.lineTo(...this.toScreen(...p));
    }
    g.stroke();
  },

  /** Each vehicle's place in the formation, as a ghost. */
  drawPlaces(g, vehicles, radius) {
    if (!this.leader || this.places.length !== vehicles.length) return;
    g.strokeStyle = "rgba(180,190,200,0.35)";
    const ghosts = new Path2D(), r = Math.max(2, radius * 0.6);
    for (const p of this.places) {
      const [x, y] = this.toScreen(this.leader.position.x + p.x, this.leader.position.y + p.y);
      ghosts.moveTo(x + r, y);
      ghosts.arc(x, y, r, 0, 2 * Math.PI);
    }
    g.stroke(ghosts);
  },

  /** The bodies, one path per colour (the error in COLOURS steps), and
   * the headings to the handle points, one path for all. */
  drawVehicles(g, vehicles, radius) {
    // The error colours, then red (faulted), then the failures'.
    const bodies = Array.from({ length: COLOURS + 1 + FAILING.length }, () => new Path2D());
    const headings = new Path2D();
    vehicles.forEach((v, i) => {
      const [x, y] = this.toScreen(v.x, v.y);
      const e = this.shape ? this.shape[i] : v.error;
      const failing = FAILING.findIndex(([status]) => status === v.status);
      const k = v.status === "ok" ? Math.min(COLOURS - 1, Math.floor((Math.max(0, e ?? 0) / RED_AT) * COLOURS)) : failing >= 0 ? COLOURS + 1 + failing : COLOURS;
      bodies[k].moveTo(x + radius, y);
      bodies[k].arc(x, y, radius, 0, 2 * Math.PI);
      const [hx, hy] = this.toScreen(v.handle.x, v.handle.y);
      headings.moveTo(x, y);
      headings.lineTo(hx, hy);
      headings.rect(hx - 1.5, hy - 1.5, 3, 3);
    });
    bodies.forEach((path, k) => {
      g.fillStyle = k > COLOURS ? FAILING[k - COLOURS - 1][1] : k === COLOURS ? "#ff4040" : errorColour(((k + 0.5) / COLOURS) * RED_AT);
      g.fill(path);
    });
    g.strokeStyle = "#e8eef4";
    g.stroke(headings);
  },

  /** Contacts and faults flash where they happen. */
  drawFlashes(g, vehicles, radius, now) {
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
  },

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
  },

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
    // While links are modelled: what it hears, from whom (L: the leader), how old.
    const heard = ((this.past ?? this.cur)?.links ?? []).filter((l) => l.to === this.hover);
    const links = heard.length ? ` · heard ${heard.map((l) => `${l.from ?? "L"}: ${l.state === "down" ? "down" : `${l.age} steps${l.state === "lost" ? " (lost)" : ""}`}`).join(", ")}` : "";
    const status = v.status && v.status !== "ok" ? ` · ${v.status}` : "";
    const text = `vehicle ${this.hover}${status} · error ${v.error.toFixed(3)} · clearance ${v.clearance === undefined || v.clearance === null ? "–" : v.clearance.toFixed(2)}${links}`;
    g.font = "12px system-ui";
    const w = g.measureText(text).width + 10;
    g.fillStyle = "rgba(16,20,24,0.9)";
    g.fillRect(hx + 10, hy - 24, w, 18);
    g.fillStyle = "#dde4ea";
    g.fillText(text, hx + 15, hy - 11);
  },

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
  },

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
  },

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
  },
};
