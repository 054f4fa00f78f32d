// How the dashboard's view performs in headless Chromium: for sessions of
// 12, 1,000 and 10,000 vehicles streaming at 25 Hz, the time from loading
// the page to the first drawn frame, the interval between drawn frames,
// and the time one frame's drawing takes. A measurement, not a test:
// docs/dashboard.md has its figures. Usage:
//   node dashboard_perf.cjs BASE_URL [VEHICLES,...]
"use strict";

const { withBrowser } = require("./chromium.cjs");

const base = process.argv[2].replace(/\/?$/, "/");
const counts = (process.argv[3] || "12,1000,10000").split(",").map(Number);

/** n vehicles on a circle around the leader, each linked to the next. */
function circle(n) {
  const vehicles = [], formation = [];
  const r = Math.max(10, n / 6);
  for (let i = 0; i < n; i++) {
    const a = (2 * Math.PI * i) / n, b = (2 * Math.PI * ((i + 1) % n)) / n;
    vehicles.push({ x: r * Math.cos(a) + 2, y: r * Math.sin(a) - 1, theta: 0 });
    formation.push({
      leader_offset: { x: r * Math.cos(a), y: r * Math.sin(a) },
      neighbours: [{ index: (i + 1) % n, offset: { x: r * (Math.cos(a) - Math.cos(b)), y: r * (Math.sin(a) - Math.sin(b)) } }],
    });
  }
  return {
    vehicles,
    formation: { vehicles: formation },
    rate_hz: 25,
    record: false,
    leader: { position: { x: 0, y: 0 }, mode: { mode: "path", waypoints: [{ x: 0, y: 0 }, { x: 30, y: 0 }], speed: 1, looping: true } },
  };
}

const percentile = (xs, p) => {
  const s = [...xs].sort((a, b) => a - b);
  return s[Math.min(s.length - 1, Math.round((p / 100) * (s.length - 1)))];
};

withBrowser(async (browser) => {
  const results = [];
  {
    for (const n of counts) {
      const created = await (await fetch(new URL("v1/sessions", base), { method: "POST", headers: { "content-type": "application/json" }, body: JSON.stringify(circle(n)) })).json();
      if (!created.id) throw new Error(`creating ${n} vehicles: ${JSON.stringify(created)}`);
      const page = await browser.newPage();
      const t0 = Date.now();
      await page.goto(`${base}#/sessions/${created.id}`, { waitUntil: "domcontentloaded" });
      await page.waitForFunction(() => window.formationView?.drawn?.vehicles > 0, { timeout: 60000 });
      const firstFrame = Date.now() - t0;
      // Ten seconds of frames: each rAF interval, and each draw's own time.
      const m = await page.evaluate(
        () =>
          new Promise((resolve) => {
            const v = window.formationView;
            const draw = v.draw.bind(v);
            const costs = [], intervals = [];
            let last = null, states = 0;
            const onState = v.state.bind(v);
            v.state = (s) => {
              states += 1;
              onState(s);
            };
            v.draw = (t) => {
              const a = performance.now();
              draw(t);
              costs.push(performance.now() - a);
              if (last !== null) intervals.push(t - last);
              last = t;
            };
            setTimeout(() => resolve({ costs, intervals, states }), 10000);
          }),
      );
      results.push({
        vehicles: n,
        first_frame_ms: firstFrame,
        frames_per_s: m.intervals.length / 10,
        states_per_s: m.states / 10,
        frame_interval_ms: { p50: percentile(m.intervals, 50), p95: percentile(m.intervals, 95), max: Math.max(...m.intervals) },
        draw_ms: { p50: percentile(m.costs, 50), p95: percentile(m.costs, 95) },
      });
      await page.close();
      await fetch(new URL(`v1/sessions/${created.id}`, base), { method: "DELETE" });
    }
  }
  return results;
}, { gpu: true });
