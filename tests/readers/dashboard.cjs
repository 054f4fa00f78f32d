// The dashboard in a real browser: headless Chromium (Debian's `chromium`,
// or $CHROMIUM) driven by puppeteer-core against a running server. Prints
// a JSON report of what a user would see; tests/web.rs holds it to the
// server's own state. Usage: node dashboard.cjs BASE_URL
"use strict";

const puppeteer = require("puppeteer-core");

const base = process.argv[2].replace(/\/?$/, "/");
const chromium = process.env.CHROMIUM || "/usr/bin/chromium";

async function api(path, init) {
  const r = await fetch(new URL(path, base), init);
  return r.json();
}

async function main() {
  const browser = await puppeteer.launch({
    executablePath: chromium,
    headless: true,
    args: ["--no-sandbox", "--disable-gpu", "--window-size=1280,800"],
    defaultViewport: { width: 1280, height: 800 },
  });
  const report = { console_errors: [] };
  try {
    const page = await browser.newPage();
    page.on("console", (m) => m.type() === "error" && report.console_errors.push(m.text()));
    page.on("pageerror", (e) => report.console_errors.push(String(e)));

    // The sessions page lists the demo, live.
    const t0 = Date.now();
    await page.goto(base, { waitUntil: "domcontentloaded" });
    await page.waitForSelector("tr[data-session]", { timeout: 10000 });
    report.sessions_listed = await page.$$eval("tr[data-session]", (rows) => rows.map((r) => Number(r.dataset.session)));
    report.first_row = await page.$eval("tr[data-session]", (r) => r.innerText);

    // Its view draws the vehicles where the server has them.
    const id = report.sessions_listed[0];
    await page.goto(`${base}#/sessions/${id}`, { waitUntil: "domcontentloaded" });
    await page.waitForFunction(() => window.formationView?.drawn?.vehicles > 0, { timeout: 10000 });
    report.first_frame_ms = Date.now() - t0;
    // Two drawn ticks a second apart: it moves.
    const tickA = await page.evaluate(() => window.formationView.drawn.tick);
    await new Promise((r) => setTimeout(r, 1000));
    const scene = await page.evaluate(() => {
      const v = window.formationView;
      const state = v.cur;
      const canvas = v.canvas;
      const g = canvas.getContext("2d");
      const dpr = window.devicePixelRatio || 1;
      // The colour drawn at each vehicle's centre, and at a far corner.
      const at = (x, y) => Array.from(g.getImageData(Math.round(x * dpr), Math.round(y * dpr), 1, 1).data);
      const pixels = state.vehicles.map((s) => at(...v.toScreen(s.x, s.y)));
      return { drawn: v.drawn, tick: state.tick, pixels, background: at(2, 2), links: v.links.length, obstacles: v.obstacles.size };
    });
    report.ticks_drawn = [tickA, scene.drawn.tick];
    report.vehicles_drawn = scene.drawn.vehicles;
    report.vehicles_with_paint = scene.pixels.filter((p) => p[3] > 0 && (p[0] > 60 || p[1] > 60)).length;
    report.background = scene.background;
    report.links = scene.links;
    report.obstacles_drawn = scene.obstacles;

    // A click sends the leader there.
    const box = await (await page.$("canvas.scene")).boundingBox();
    const click = { x: box.x + box.width * 0.75, y: box.y + box.height * 0.3 };
    const target = await page.evaluate((x, y) => window.formationView.toWorld(x, y), click.x - box.x, click.y - box.y);
    await page.mouse.click(click.x, click.y);
    await new Promise((r) => setTimeout(r, 500));
    report.clicked_world = target;
    report.leader_after_click = (await api(`v1/sessions/${id}/leader`)).mode;

    // Pause from the view; the server says paused; resume.
    await page.click("div.side button");
    await new Promise((r) => setTimeout(r, 500));
    report.status_after_pause = (await api(`v1/sessions/${id}`)).status;
    await page.click("div.side button");
    await new Promise((r) => setTimeout(r, 500));
    report.status_after_resume = (await api(`v1/sessions/${id}`)).status;
  } finally {
    await browser.close();
  }
  process.stdout.write(JSON.stringify(report) + "\n");
}

main().catch((e) => {
  console.error(e);
  process.exit(1);
});
