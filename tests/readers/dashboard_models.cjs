// The models beyond the paper in the dashboard, in headless Chromium: the
// links switch turns lossy links on, the loss slider sets their loss, the
// links are drawn by their states (solid, dashed, gone), a vehicle is made
// silent from the failure row and drawn so, the wheels switched on, and a
// refused failure shows its field. Prints a JSON report, which tests/web.rs checks against the API.
// Usage: node dashboard_models.cjs BASE_URL SESSION_ID
"use strict";

const { withBrowser } = require("./chromium.cjs");

const base = process.argv[2].replace(/\/?$/, "/");
const id = Number(process.argv[3]);

withBrowser(async (browser) => {
  const report = { page_errors: [] };
  const page = await browser.newPage();
  page.on("pageerror", (e) => report.page_errors.push(String(e)));
  await page.setViewport({ width: 1200, height: 900 });
  await page.goto(`${base}#/sessions/${id}`, { waitUntil: "domcontentloaded" });
  await page.waitForFunction(() => window.formationView?.modelControls && window.formationView.cur, { timeout: 15000 });
  report.before = await page.evaluate(() => ({
    links_switch: document.querySelector("input.model-comm").checked,
    loss_disabled: document.querySelector("input.model-comm-loss-p").disabled,
    drawn_links: window.formationView.drawnLinks,
  }));
  // The switch: links on, with the default 30 % loss, until the frames carry them.
  await page.click("input.model-comm");
  await page.waitForFunction(() => window.formationView.drawnLinks && window.formationView.models.comm, { timeout: 10000 });
  // The slider: 60 % loss, sent on change.
  await page.$eval("input.model-comm-loss-p", (s) => { s.value = "0.6"; s.dispatchEvent(new Event("input")); s.dispatchEvent(new Event("change")); });
  await page.waitForFunction(() => window.formationView.models.comm?.loss?.p === 0.6, { timeout: 10000 });
  // At that loss some link is lost (dashed) in a drawn frame soon.
  await page.waitForFunction(() => window.formationView.drawnLinks?.lost > 0, { timeout: 10000 });
  report.drawn_lost = await page.evaluate(() => window.formationView.drawnLinks);
  report.loss_shown = await page.$eval("input.model-comm-loss-p", (s) => ({ value: Number(s.value), disabled: s.disabled, text: s.nextSibling.textContent }));
  // Vehicle 1 silent: its links are down, and not drawn.
  await page.$eval("input.failure-vehicle", (i) => { i.value = "1"; });
  await page.select("select.failure-kind", "silent");
  await page.click("button.failure-apply");
  await page.waitForFunction(() => window.formationView.cur.vehicles[1]?.status === "silent" && window.formationView.drawnLinks?.down > 0, { timeout: 10000 });
  report.silent = await page.evaluate(() => ({ status: window.formationView.cur.vehicles[1].status, drawn: window.formationView.drawnLinks }));
  // The wheels' switch: on, with their default limit.
  await page.click("input.model-actuation");
  await page.waitForFunction(() => window.formationView.models.actuation, { timeout: 10000 });
  // A vehicle that is not there is refused, the field named beside the controls.
  await page.$eval("input.failure-vehicle", (i) => { i.value = "999"; });
  await page.click("button.failure-apply");
  await page.waitForFunction(() => document.querySelector(".model-error").textContent.length > 0, { timeout: 10000 });
  report.refused = await page.$eval(".model-error", (e) => e.textContent);
  // The links' model off: perfect links, but vehicle 1 is still silent,
  // so its links stay down (and the rest up, none lost).
  await page.click("input.model-comm");
  await page.waitForFunction(() => window.formationView.models.comm === null, { timeout: 10000 });
  const after = await page.evaluate(() => performance.now());
  await page.waitForFunction((t) => window.formationView.cur.at > t + 300, { timeout: 10000 }, after);
  report.after_off = await page.evaluate(() => ({
    links_switch: document.querySelector("input.model-comm").checked,
    loss_disabled: document.querySelector("input.model-comm-loss-p").disabled,
    lost: window.formationView.drawnLinks?.lost,
    down: window.formationView.drawnLinks?.down > 0,
  }));
  return report;
});
