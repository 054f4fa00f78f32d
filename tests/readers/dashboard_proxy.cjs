// The dashboard behind a reverse proxy, under a path prefix, over TLS, in
// headless Chromium. This script is the proxy: HTTPS on an ephemeral port
// (the certificate the test made), `/formation/...` forwarded to the
// server's `/...` (itself HTTPS), WebSocket upgrades included, anything
// else 404. The page is loaded from the proxy and the server directly.
// Usage: node dashboard_proxy.cjs SERVER_HTTPS_URL CERT_PEM KEY_PEM
"use strict";

const fs = require("fs");
const https = require("https");
const tls = require("tls");
const { withBrowser } = require("./chromium.cjs");

const backend = new URL(process.argv[2]);
const [cert, key] = [fs.readFileSync(process.argv[3]), fs.readFileSync(process.argv[4])];
const PREFIX = "/formation/";

/** The proxy: strips the prefix, keeps the rest (the client's Host and Origin too). */
function proxy() {
  const seen = [];
  const server = https.createServer({ cert, key }, (req, res) => {
    seen.push(req.url);
    if (!req.url.startsWith(PREFIX)) {
      res.writeHead(404).end("not under the prefix");
      return;
    }
    const up = https.request(
      { host: backend.hostname, port: backend.port, path: "/" + req.url.slice(PREFIX.length), method: req.method, headers: req.headers, rejectUnauthorized: false },
      (r) => {
        res.writeHead(r.statusCode, r.headers);
        r.pipe(res);
      },
    );
    up.on("error", (e) => res.writeHead(502).end(String(e)));
    req.pipe(up);
  });
  server.on("upgrade", (req, socket, head) => {
    seen.push(req.url);
    if (!req.url.startsWith(PREFIX)) return socket.end("HTTP/1.1 404 Not Found\r\n\r\n");
    const up = tls.connect({ host: backend.hostname, port: Number(backend.port), rejectUnauthorized: false, servername: "localhost" }, () => {
      const lines = [`${req.method} /${req.url.slice(PREFIX.length)} HTTP/1.1`];
      for (let i = 0; i < req.rawHeaders.length; i += 2) lines.push(`${req.rawHeaders[i]}: ${req.rawHeaders[i + 1]}`);
      up.write(lines.join("\r\n") + "\r\n\r\n");
      up.write(head);
      up.pipe(socket);
      socket.pipe(up);
    });
    up.on("error", () => socket.destroy());
    socket.on("error", () => up.destroy());
  });
  return new Promise((resolve) => server.listen(0, "127.0.0.1", () => resolve({ server, seen, port: server.address().port })));
}

/** Loads `base` and opens session 1: what the page fetched, where its socket went, what it drew, and whether a click steered. */
async function visit(browser, base) {
  const page = await browser.newPage();
  const out = { errors: [], requests: [], failed: [] };
  page.on("pageerror", (e) => out.errors.push(String(e)));
  page.on("console", (m) => m.type() === "error" && out.errors.push(m.text()));
  page.on("request", (r) => out.requests.push(r.url()));
  page.on("requestfailed", (r) => out.failed.push(r.url()));
  await page.evaluateOnNewDocument(() => {
    const W = window.Worker;
    window.Worker = class extends W {
      postMessage(m, t) {
        if (m?.open) window.__socket = m.open;
        return super.postMessage(m, t);
      }
    };
  });
  await page.goto(base, { waitUntil: "domcontentloaded" });
  await page.waitForSelector("tr[data-session]", { timeout: 10000 });
  out.sessions = await page.$$eval("tr[data-session]", (rows) => rows.map((r) => Number(r.dataset.session)));
  await page.goto(`${base}#/sessions/1`, { waitUntil: "domcontentloaded" });
  await page.waitForFunction(() => window.formationView?.drawn?.vehicles > 0, { timeout: 10000 });
  out.socket = await page.evaluate(() => window.__socket);
  out.drawn = await page.evaluate(() => window.formationView.drawn.vehicles);
  out.connection = await page.$eval("#conn", (c) => c.textContent);
  const box = await (await page.$("canvas.scene")).boundingBox();
  out.clicked = await page.evaluate((x, y) => window.formationView.toWorld(x, y), box.width * 0.7, box.height * 0.35);
  await page.mouse.click(box.x + box.width * 0.7, box.y + box.height * 0.35);
  out.leader = await page.waitForFunction((t) => {
    const m = window.formationView.leader?.mode;
    return m?.mode === "go_to" && Math.hypot(m.target.x - t[0], m.target.y - t[1]) < 0.5 && m.target;
  }, { timeout: 5000 }, out.clicked).then((h) => h.jsonValue()).catch(() => null);
  await page.close();
  return out;
}

withBrowser(async (browser) => {
  const p = await proxy();
  try {
    const proxied = await visit(browser, `https://localhost:${p.port}${PREFIX}`);
    const direct = await visit(browser, `https://localhost:${backend.port}/`);
    // The server's own leader now, straight from its API.
    const server_leader = await new Promise((resolve, reject) =>
      https.get(new URL("v1/sessions/1/leader", backend), { rejectUnauthorized: false }, (r) => {
        let body = "";
        r.on("data", (c) => (body += c));
        r.on("end", () => resolve(JSON.parse(body)));
      }).on("error", reject),
    );
    return { prefix: PREFIX, proxy_port: p.port, proxied, direct, server_leader, proxy_saw: p.seen };
  } finally {
    p.server.close();
  }
}, { args: ["--ignore-certificate-errors"] });
