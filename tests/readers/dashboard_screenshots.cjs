// The screenshots in docs/images: the sessions page and the demo's view
// with its plots, a vehicle hovered. Not a test; run against a fresh
// `formation-server` (its demo as session 1), within 20 s of its start:
//   node dashboard_screenshots.cjs BASE_URL OUT_DIR
"use strict";

const path = require("path");
const { withBrowser } = require("./chromium.cjs");

const base = process.argv[2].replace(/\/?$/, "/");
const out = process.argv[3];

withBrowser(async (browser) => {
  const page = await browser.newPage();
  await page.setViewport({ width: 1400, height: 560 });
  // A second session, so that the list is a list.
  await fetch(new URL("v1/sessions", base), { method: "POST", headers: { "content-type": "application/json" }, body: JSON.stringify({ preset: "paper-fig6-diamond", name: "diamond", real_time_factor: 2 }) });
  await page.goto(base, { waitUntil: "domcontentloaded" });
  await page.waitForSelector("tr[data-session]");
  await new Promise((r) => setTimeout(r, 1500));
  await page.screenshot({ path: path.join(out, "dashboard-sessions.png") });
  await page.setViewport({ width: 1400, height: 1300 });
  await page.goto(`${base}#/sessions/1`, { waitUntil: "domcontentloaded" });
  await page.waitForFunction(() => window.formationView?.drawn?.vehicles > 0);
  // In the passage (the demo is at ten times real time: about 23 s after
  // the server started), with the minute before it plotted; a vehicle hovered.
  await page.waitForFunction(() => window.formationView.cur?.sim_time > 232, { timeout: 120000, polling: 100 });
  const box = await (await page.$("canvas.scene")).boundingBox();
  const [x, y] = await page.evaluate(() => {
    const v = window.formationView, d = v.drawnVehicles[2];
    return v.toScreen(d.x, d.y);
  });
  await page.mouse.move(box.x + x, box.y + y);
  await new Promise((r) => setTimeout(r, 300));
  await page.screenshot({ path: path.join(out, "dashboard-view.png") });
  return { written: ["dashboard-sessions.png", "dashboard-view.png"] };
});
