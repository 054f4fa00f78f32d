// A session's past in the dashboard, in headless Chromium: the timeline
// spans the session's history with its commands marked; dragging it to a
// tick draws that tick's state; "resume from here" takes the session
// back; "fork from here" opens the fork in a tab of its own. Prints a JSON
// report, which tests/web.rs checks against the API.
// Usage: node dashboard_history.cjs BASE_URL SESSION_ID TICK
"use strict";

const { withBrowser } = require("./chromium.cjs");

const base = process.argv[2].replace(/\/?$/, "/");
const id = Number(process.argv[3]);
const tick = Number(process.argv[4]);

withBrowser(async (browser) => {
  const report = { page_errors: [] };
  const page = await browser.newPage();
  page.on("pageerror", (e) => report.page_errors.push(String(e)));
  await page.setViewport({ width: 1200, height: 900 });
  await page.goto(`${base}#/sessions/${id}`, { waitUntil: "domcontentloaded" });
  await page.waitForFunction(() => window.formationView?.timelineHistory && window.formationView.cur, { timeout: 15000 });
  report.slider = await page.$eval("input.timeline", (s) => ({ min: Number(s.min), max: Number(s.max), value: Number(s.value) }));
  report.marks = await page.$$eval(".marks .mark", (ms) => ms.map((m) => m.title));
  // Dragged to the tick: that state is drawn, with the obstacles of then.
  await page.$eval("input.timeline", (s, t) => { s.value = String(t); s.dispatchEvent(new Event("input")); }, tick);
  await page.waitForFunction((t) => window.formationView.drawn?.tick === t && window.formationView.drawn.past, { timeout: 10000 }, tick);
  report.drawn = await page.evaluate(() => {
    const v = window.formationView;
    return {
      tick: v.drawn.tick,
      vehicles: v.drawnVehicles.map((x) => [x.x, x.y]),
      obstacles: [...v.pastObstacles.values()],
      info: v.pastInfo.textContent,
    };
  });
  // Resume from here: the session goes back to the tick.
  await page.click("button.seek");
  await page.waitForFunction(() => !window.formationView.past, { timeout: 10000 });
  report.after_seek = await page.evaluate(() => window.formationView.pastInfo.textContent);
  // Then fork from half that tick: a new tab opens on the fork (the last
  // thing done here: the page that opened it is not driven further).
  await page.waitForFunction((t) => Number(document.querySelector("input.timeline").max) === t, { timeout: 10000 }, tick);
  await page.$eval("input.timeline", (s, t) => { s.value = String(t); s.dispatchEvent(new Event("input")); }, tick / 2);
  await page.waitForFunction((t) => window.formationView.drawn?.tick === t && window.formationView.drawn.past, { timeout: 10000 }, tick / 2);
  const opened = new Promise((resolve) => browser.once("targetcreated", resolve));
  await page.click("button.fork");
  const target = await Promise.race([opened, new Promise((r) => setTimeout(() => r(null), 10000))]);
  report.fork_tab = target ? target.url() : null;
  // The fork's tab draws the original's vehicles as ghosts over its own.
  const tab = target ? await target.page() : null;
  if (tab) {
    await tab.waitForFunction(() => window.formationView?.ghostsDrawn && window.formationView.drawn?.vehicles > 0, { timeout: 15000 });
    report.ghosts = await tab.evaluate(() => ({ ...window.formationView.ghostsDrawn, own: window.formationView.drawn.vehicles }));
  }
  return report;
});
