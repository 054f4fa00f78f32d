// Headless Chromium for the dashboard's browser scripts: Debian's
// `chromium` (or $CHROMIUM) through puppeteer-core, which downloads none.
"use strict";

const puppeteer = require("puppeteer-core");

/** Runs `body(browser)` in a fresh headless Chromium, prints what it
 * returns as one JSON line, and exits non-zero if it throws. `gpu: true`
 * leaves Chromium's own rendering choice (for measurements); `args`
 * are more of Chromium's switches. */
async function withBrowser(body, { gpu = false, args = [] } = {}) {
  try {
    const browser = await puppeteer.launch({
      executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
      headless: true,
      args: ["--no-sandbox", "--disable-dev-shm-usage", "--window-size=1280,800", ...(gpu ? [] : ["--disable-gpu"]), ...args],
      defaultViewport: { width: 1280, height: 800 },
    });
    let out;
    try {
      out = await body(browser);
    } finally {
      await browser.close();
    }
    process.stdout.write(JSON.stringify(out) + "\n");
  } catch (e) {
    console.error(e);
    process.exit(1);
  }
}

module.exports = { withBrowser };
