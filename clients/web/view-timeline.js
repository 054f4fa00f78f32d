// The timeline under a session's view: the span of ticks its history
// holds, with the commands on it. Dragging it shows the state of a past
// tick (read-only: the session keeps running, or stays paused); from
// there the session can resume (a seek) or be forked, the fork opening in
// a tab of its own beside this one.

import { el } from "./dom.js";

/** How often the history's span is read again, ms. */
const HISTORY_EVERY = 2000;

export const timeline = {
  buildTimeline() {
    this.past = null;
    this.scrubbing = false;
    this.slider = el("input", { type: "range", class: "timeline", min: 0, max: 0, value: 0, step: 1, oninput: () => this.scrub() });
    this.marks = el("div", { class: "marks" });
    this.pastInfo = el("span", { class: "muted past-info" }, "live");
    this.liveButton = el("button", { class: "live", disabled: true, onclick: () => this.backToLive() }, "live");
    this.seekButton = el("button", { class: "seek", disabled: true, onclick: () => this.resumeHere() }, "resume from here");
    this.forkButton = el("button", { class: "fork", disabled: true, onclick: () => this.forkHere() }, "fork from here");
    this.forkLink = el("span", { class: "fork-link" });
    const steer = this.role === "operator" || this.role === "admin";
    this.seekButton.hidden = !steer;
    this.forkButton.hidden = !steer;
    this.historyTimer = setInterval(() => this.readHistory(), HISTORY_EVERY);
    this.readHistory();
    return el(
      "div",
      { class: "timeline-box" },
      el("div", { class: "track" }, this.marks, this.slider),
      el("div", { class: "row" }, this.pastInfo, this.liveButton, this.seekButton, this.forkButton, this.forkLink),
    );
  },

  closeTimeline() {
    clearInterval(this.historyTimer);
  },

  async readHistory() {
    let h;
    try {
      h = await this.api.history(this.id);
    } catch {
      return;
    }
    this.span = h;
    const atEnd = !this.past;
    this.slider.min = String(h.first_tick);
    this.slider.max = String(h.last_tick);
    if (atEnd) this.slider.value = String(h.last_tick);
    const width = Math.max(1, h.last_tick - h.first_tick);
    this.marks.replaceChildren(
      ...h.commands.filter((c) => c.event.kind !== "advanced").map((c) => {
        const m = el("span", { class: `mark mark-${c.event.kind}`, title: `tick ${c.tick}: ${c.event.kind.replaceAll("_", " ")}` });
        // Through the style object: the page's CSP refuses style attributes.
        m.style.left = `${(100 * (Math.min(c.tick, h.last_tick) - h.first_tick)) / width}%`;
        return m;
      }),
    );
    this.timelineHistory = h;
  },

  /** Shows the state of the tick under the slider, once the last fetch is in. */
  async scrub() {
    const tick = Number(this.slider.value);
    if (this.span && tick >= this.span.last_tick && !this.past) return;
    this.wanted = tick;
    if (this.scrubbing) return;
    this.scrubbing = true;
    try {
      while (this.wanted !== null) {
        const t = this.wanted;
        this.wanted = null;
        const s = await this.api.pastState(this.id, t);
        this.past = s;
        this.pastObstacles = new Map(s.obstacles.map((o) => [o.id, o]));
        this.pastInfo.textContent = `tick ${s.tick} · t = ${s.sim_time.toFixed(2)} s · error max ${s.metrics.formation_error_max.toFixed(3)} (the past; the session goes on)`;
      }
    } catch (err) {
      this.message.textContent = err.field ? `${err.field}: ${err.message}` : err.message;
    } finally {
      this.scrubbing = false;
    }
    this.updateTimelineButtons();
  },

  backToLive() {
    this.past = null;
    this.pastObstacles = null;
    this.pastInfo.textContent = "live";
    if (this.span) this.slider.value = this.slider.max;
    this.updateTimelineButtons();
  },

  async resumeHere() {
    if (!this.past) return;
    this.message.textContent = "";
    try {
      await this.api.seek(this.id, this.past.tick);
      this.backToLive();
      this.readHistory();
    } catch (err) {
      this.message.textContent = err.field ? `${err.field}: ${err.message}` : err.message;
    }
  },

  async forkHere() {
    if (!this.past) return;
    this.message.textContent = "";
    try {
      const f = await this.api.fork(this.id, { tick: this.past.tick });
      // Opened against this session, its vehicles as ghosts over the fork's.
      const href = `#/sessions/${f.id}/compare/${this.id}`;
      this.forkLink.replaceChildren(el("a", { href, target: "_blank", class: "fork-opened" }, `fork ${f.id}`));
      this.lastFork = f.id;
      window.open(href, "_blank", "noopener");
    } catch (err) {
      this.message.textContent = err.field ? `${err.field}: ${err.message}` : err.message;
    }
  },

  updateTimelineButtons() {
    const past = !!this.past;
    this.liveButton.disabled = !past;
    this.seekButton.disabled = !past;
    this.forkButton.disabled = !past;
  },
};
