// The dashboard's experiments pages in headless Chromium: an experiment
// started from the form, followed to the end, its plot drawn, its grid
// points listed; a click on the plot opens that setting's first run as a
// session. Prints a JSON report. Usage: node dashboard_experiments.cjs BASE_URL
"use strict";

const { withBrowser } = require("./chromium.cjs");

const base = process.argv[2].replace(/\/?$/, "/");

withBrowser(async (browser) => {
  const report = { page_errors: [] };
  const page = await browser.newPage();
  page.on("pageerror", (e) => report.page_errors.push(String(e)));
  await page.setViewport({ width: 1200, height: 900 });
  await page.goto(base, { waitUntil: "domcontentloaded" });
  await page.waitForSelector("#experiments-link", { timeout: 10000 });
  await page.click("#experiments-link");
  await page.waitForSelector("#experiment-form select[name=preset] option", { timeout: 10000 });
  await page.select("#experiment-form select[name=preset]", "paper-fig8b-triangle");
  const set = async (name, value) => {
    await page.$eval(`#experiment-form input[name=${name}]`, (i, v) => { i.value = v; }, String(value));
  };
  await set("path1", "params.gains.k_vl");
  await set("from1", 0.01);
  await set("to1", 0.05);
  await set("count1", 3);
  await set("seeds", 4);
  await set("until", 20);
  await page.click("#experiment-form button[type=submit]");
  await page.waitForFunction(() => /^#\/experiments\/\d+$/.test(location.hash), { timeout: 10000 });
  const id = Number((await page.evaluate(() => location.hash)).split("/").pop());
  await page.waitForFunction(() => document.querySelector("#experiment-progress")?.dataset.status === "done", { timeout: 60000 });
  report.experiment = id;
  report.progress = await page.$eval("#experiment-progress", (p) => p.textContent);
  report.groups = await page.$$eval("#experiment-groups tbody tr", (rows) => rows.map((r) => [...r.cells].map((c) => c.textContent)));
  // The plot: pixels that are neither white nor the page's background.
  report.plot_inked = await page.$eval("#experiment-plot", (c) => {
    const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
    let n = 0;
    for (let i = 0; i < d.length; i += 4) if (d[i] < 200 || d[i + 1] < 200) n++;
    return n;
  });
  // The list shows it, done.
  await page.goto(`${base}#/experiments`, { waitUntil: "domcontentloaded" });
  await page.waitForSelector(`tr[data-experiment="${id}"]`, { timeout: 10000 });
  report.listed = await page.$eval(`tr[data-experiment="${id}"]`, (r) => [...r.cells].map((c) => c.textContent));
  // A click on the middle point (k_vl 0.03): its first run as a session.
  await page.goto(`${base}#/experiments/${id}`, { waitUntil: "domcontentloaded" });
  await page.waitForFunction(() => document.querySelector("#experiment-progress")?.dataset.status === "done", { timeout: 10000 });
  const box = await (await page.$("#experiment-plot")).boundingBox();
  const target = await page.evaluate(() => {
    const c = document.querySelector("#experiment-plot");
    return { w: c.width, h: c.height };
  });
  // The points are drawn from left to right: the middle one is the second.
  const middle = await page.evaluate(() => {
    const view = window.formationExperiment;
    const h = view.hits[1];
    return { x: (h.x0 + h.x1) / 2, y: (h.y0 + h.y1) / 2, values: h.values };
  });
  await page.mouse.click(box.x + (middle.x * box.width) / target.w, box.y + (middle.y * box.height) / target.h);
  await page.waitForFunction(() => /^#\/sessions\/\d+$/.test(location.hash), { timeout: 10000 });
  report.clicked = middle.values;
  report.session = Number((await page.evaluate(() => location.hash)).split("/").pop());
  return report;
});
