// The dashboard on a server that needs tokens, in headless Chromium: it
// asks for a token, and shows what the token's role allows. Usage:
// node dashboard_auth.cjs BASE_URL VIEWER_TOKEN OPERATOR_TOKEN
"use strict";

const { withBrowser } = require("./chromium.cjs");

const [base, viewer, operator] = [process.argv[2].replace(/\/?$/, "/"), process.argv[3], process.argv[4]];
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

async function signIn(page, token) {
  await page.goto(base, { waitUntil: "domcontentloaded" });
  await page.waitForSelector("#token-form input", { timeout: 10000 });
  await page.type("#token-form input", token);
  await page.click("#token-form button");
}

withBrowser(async (browser) => {
  const report = { page_errors: [] };
  {
    // A fresh context per token: the token is kept for the tab only.
    for (const [name, token] of [["viewer", viewer], ["operator", operator]]) {
      const context = await browser.createBrowserContext();
      const page = await context.newPage();
      page.on("pageerror", (e) => report.page_errors.push(String(e)));
      await signIn(page, token);
      await page.waitForSelector("tr[data-session]", { timeout: 10000 });
      const sessions = await page.evaluate(() => ({
        role: document.body.dataset.role,
        create_form: !!document.querySelector("form.inline select[name=preset]"),
        delete_buttons: [...document.querySelectorAll("tr[data-session] button")].filter((b) => b.textContent === "delete").length,
        pause_buttons: [...document.querySelectorAll("tr[data-session] button")].filter((b) => b.textContent === "pause" || b.textContent === "resume").length,
      }));
      const id = await page.$eval("tr[data-session]", (r) => Number(r.dataset.session));
      await page.goto(`${base}#/sessions/${id}`, { waitUntil: "domcontentloaded" });
      await page.waitForFunction(() => window.formationView?.drawn?.vehicles > 0, { timeout: 10000 });
      const view = await page.evaluate(() => ({
        steer_visible: !document.querySelector("section.steer").hidden,
        settings_visible: !document.querySelector("section.settings-section").hidden,
        token_kept: sessionStorage.getItem("formation-token") !== null,
      }));
      // A click on the scene: an operator's sends the leader there.
      const box = await (await page.$("canvas.scene")).boundingBox();
      const before = await (await fetch(new URL(`v1/sessions/${id}/leader`, base), { headers: { authorization: `Bearer ${operator}` } })).json();
      await page.mouse.click(box.x + box.width * 0.3, box.y + box.height * 0.7);
      await sleep(600);
      const after = await (await fetch(new URL(`v1/sessions/${id}/leader`, base), { headers: { authorization: `Bearer ${operator}` } })).json();
      report[name] = { ...sessions, ...view, leader_before: before.mode, leader_after: after.mode };
      await context.close();
    }
  }
  {
    // A link that carries the token, as the server prints on a first start:
    // no form, the token kept for the tab and gone from the address bar.
    const context = await browser.createBrowserContext();
    const page = await context.newPage();
    page.on("pageerror", (e) => report.page_errors.push(String(e)));
    await page.goto(`${base}#access_token=${encodeURIComponent(operator)}`, { waitUntil: "domcontentloaded" });
    await page.waitForSelector("tr[data-session]", { timeout: 10000 });
    report.carried = await page.evaluate(() => ({
      role: document.body.dataset.role,
      asked: !!document.getElementById("token-form"),
      token_kept: sessionStorage.getItem("formation-token"),
      address: location.href,
    }));
    await context.close();
  }
  return report;
});
