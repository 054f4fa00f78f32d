// The dashboard's view across a server restart, in headless Chromium:
// prints `ready` once the view draws, then waits for the test to restart
// the server on the same address, and reports whether the view said it
// was reconnecting and came back live with new states.
// Usage: node dashboard_reconnect.cjs BASE_URL
"use strict";

const { withBrowser } = require("./chromium.cjs");

const base = process.argv[2].replace(/\/?$/, "/");

withBrowser(async (browser) => {
  const report = { page_errors: [], statuses: [] };
  {
    const page = await browser.newPage();
    page.on("pageerror", (e) => report.page_errors.push(String(e)));
    await page.exposeFunction("reportStatus", (s) => report.statuses.push(s));
    await page.goto(`${base}#/sessions/1`, { waitUntil: "domcontentloaded" });
    await page.waitForFunction(() => window.formationView?.drawn?.vehicles > 0, { timeout: 10000 });
    // Every change of the connection's state, as the header shows it.
    await page.evaluate(() => {
      const c = document.getElementById("conn");
      new MutationObserver(() => window.reportStatus(c.className.replace("conn ", ""))).observe(c, { attributes: true, childList: true });
    });
    const before = await page.evaluate(() => window.formationView.description.session.created_at_ms);
    process.stdout.write("ready\n");
    // The new server's session: a description with another creation time, then states.
    await page.waitForFunction((t) => window.formationView.description?.session.created_at_ms !== t, { timeout: 30000 }, before);
    const tick = await page.evaluate(() => window.formationView.drawn.tick);
    await page.waitForFunction((t) => window.formationView.drawn.tick !== t, { timeout: 10000 }, tick);
    report.came_back = true;
    report.connection = await page.$eval("#conn", (c) => c.textContent);
  }
  return report;
});
