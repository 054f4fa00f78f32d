// Another session beside this one (a fork and its parent): its vehicles
// drawn as ghosts over this view's, and its formation error plotted beside
// this one's. `#/sessions/ID/compare/OTHER` opens a view so; a fork made
// from the timeline opens so, against the session it came from.

/** How much of the other session's error curve is kept: the last minute. */
const KEPT_S = 60;

export const compare = {
  startCompare(other) {
    this.other = { id: other, cur: null, history: [] };
    this.otherStream = this.api.stream(other, {
      onState: (s) => {
        this.other.cur = s;
        this.other.history.push([s.sim_time, s.metrics.formation_error_max]);
        while (this.other.history.length && this.other.history[0][0] < s.sim_time - KEPT_S) this.other.history.shift();
      },
    });
    // A paused session sends no state until it changes.
    this.api.state(other).then((s) => { if (!this.other.cur) this.other.cur = s; }).catch(() => {});
  },

  closeCompare() {
    this.otherStream?.close();
  },

  /** The other session's vehicles as outlines, where it has them now. */
  drawGhosts(g, radius) {
    const o = this.other?.cur;
    if (!o) return;
    g.strokeStyle = "rgba(255,200,90,0.8)";
    g.setLineDash([4, 3]);
    const ghosts = new Path2D();
    for (const v of o.vehicles) {
      const [x, y] = this.toScreen(v.x, v.y);
      ghosts.moveTo(x + radius, y);
      ghosts.arc(x, y, radius, 0, 2 * Math.PI);
    }
    g.stroke(ghosts);
    g.setLineDash([]);
    this.ghostsDrawn = { session: this.other.id, tick: o.tick, vehicles: o.vehicles.map((v) => [v.x, v.y]) };
  },

  /** The other session's error (max) on this view's error plot's scales. */
  plotOther(g, sx, sy, top) {
    const h = this.other?.history;
    if (!h || h.length < 2) return;
    g.strokeStyle = "rgba(255,200,90,0.9)";
    g.setLineDash([4, 3]);
    g.beginPath();
    h.forEach((p, i) => (i ? g.lineTo(sx(p[0]), sy(Math.min(p[1], top))) : g.moveTo(sx(p[0]), sy(Math.min(p[1], top)))));
    g.stroke();
    g.setLineDash([]);
  },
};
