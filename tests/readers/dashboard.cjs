// The dashboard in a real browser: headless Chromium (Debian's `chromium`,
// or $CHROMIUM) driven by puppeteer-core against a running server. Prints
// a JSON report of what a user would see; tests/web.rs holds it to the
// server's own state. Usage: node dashboard.cjs BASE_URL
"use strict";

const { withBrowser } = require("./chromium.cjs");

const base = process.argv[2].replace(/\/?$/, "/");

const WebSocket = require("ws");

async function api(path, init) {
  const r = await fetch(new URL(path, base), init);
  return r.json();
}

/** The session's description, from a WebSocket of our own: its gains and obstacles now. */
function describe(id) {
  return new Promise((resolve, reject) => {
    const u = new URL(`v1/sessions/${id}/ws`, base);
    u.protocol = "ws:";
    const ws = new WebSocket(u);
    ws.on("message", (data) => {
      const m = JSON.parse(data);
      if (m.type === "description") {
        ws.close();
        resolve(m);
      }
    });
    ws.on("error", reject);
  });
}

const { check } = require("./api_schemas.cjs");

/** What a page says to the server and hears back, for api_schemas.cjs:
 * its fetches (from the page's responses) and its WebSocket messages
 * (from the stream's worker, which holds the socket). */
async function recordTraffic(page, traffic) {
  await page.evaluateOnNewDocument(() => {
    const W = window.Worker;
    window.__traffic = { sent: [], received: [] };
    window.Worker = class extends W {
      constructor(...a) {
        super(...a);
        this.addEventListener("message", ({ data: d }) => {
          if (d.message) window.__traffic.received.push(d.message);
          // A state's vehicles travel packed; the rest of it as received.
          else if (d.state) window.__traffic.received.push({ ...d.state, vehicles: [] });
        });
      }
      postMessage(m, t) {
        if (m?.send) window.__traffic.sent.push(JSON.parse(m.send));
        return super.postMessage(m, t);
      }
    };
  });
  const prefix = new URL(base).pathname;
  page.on("response", async (r) => {
    const u = new URL(r.url());
    const req = r.request();
    if (!u.pathname.startsWith(prefix + "v1/") || req.resourceType() === "websocket") return;
    const h = { method: req.method(), path: "/" + u.pathname.slice(prefix.length), status: r.status() };
    if (req.postData()) h.request = JSON.parse(req.postData());
    traffic.http.push(h);
    if ((r.headers()["content-type"] ?? "").startsWith("application/json")) h.response = await r.json().catch(() => undefined);
  });
  return async () => {
    const t = await page.evaluate(() => window.__traffic);
    traffic.sent.push(...t.sent);
    traffic.received.push(...t.received);
  };
}

const step = (name) => process.stderr.write(`step: ${name}\n`);
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

/** Polls `f` until it returns something truthy, or gives up with null. */
async function until(f, ms = 5000) {
  const end = Date.now() + ms;
  while (Date.now() < end) {
    const v = await f();
    if (v) return v;
    await sleep(100);
  }
  return null;
}

withBrowser(async (browser) => {
  const report = { console_errors: [] };
  const traffic = { http: [], sent: [], received: [] };
  {
    const page = await browser.newPage();
    const collect = await recordTraffic(page, traffic);
    page.on("console", (m) => m.type() === "error" && report.console_errors.push(m.text()));
    page.on("pageerror", (e) => report.console_errors.push(String(e)));
    page.on("error", (e) => report.console_errors.push(`the page crashed: ${e}`));
    page.on("close", () => process.stderr.write("the first page closed\n"));

    step('The sessions page lists');
    // The sessions page lists the demo, live.
    const t0 = Date.now();
    await page.goto(base, { waitUntil: "domcontentloaded" });
    await page.waitForSelector("tr[data-session]", { timeout: 10000 });
    report.sessions_listed = await page.$$eval("tr[data-session]", (rows) => rows.map((r) => Number(r.dataset.session)));
    report.first_row = await page.$eval("tr[data-session]", (r) => r.innerText);

    step('Its view draws');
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
      const [[prev, cur], drawn] = [v.drawnFrom, v.drawnVehicles];
      const g = v.canvas.getContext("2d");
      const dpr = window.devicePixelRatio || 1;
      // The colour drawn at each vehicle's centre as drawn, and at a far corner.
      const at = (x, y) => Array.from(g.getImageData(Math.round(x * dpr), Math.round(y * dpr), 1, 1).data);
      const pixels = drawn.map((d) => at(...v.toScreen(d.x, d.y)));
      // Each drawn vehicle lies between its last two streamed states
      // (the view interpolates): how far past that it is, at worst.
      const beyond = Math.max(...drawn.map((d, i) => {
        const c = cur.vehicles[i], p = prev ? prev.vehicles[i] : c;
        return Math.hypot(d.x - c.x, d.y - c.y) + Math.hypot(d.x - p.x, d.y - p.y) - Math.hypot(c.x - p.x, c.y - p.y);
      }));
      return { drawn: v.drawn, tick: cur.tick, pixels, beyond, background: at(2, 2), links: v.links.length, obstacles: v.obstacles.size, places: v.places.length };
    });
    // It follows the leader from the start: the leader drawn at the middle
    // (the leader of the last frame drawn, as a state may have come since).
    report.follows = await page.evaluate(() => {
      const v = window.formationView, [x, y] = v.toScreen(v.drawnLeader.x, v.drawnLeader.y);
      const r = v.rect; // the canvas as that frame measured it
      return { checked: document.querySelector("input.follow").checked, leader_off_centre_px: Math.hypot(x - r.width / 2, y - r.height / 2) };
    });
    report.ticks_drawn = [tickA, scene.drawn.tick];
    report.vehicles_drawn = scene.drawn.vehicles;
    report.vehicles_with_paint = scene.pixels.filter((p) => p[3] > 0 && (p[0] > 60 || p[1] > 60)).length;
    report.background = scene.background;
    report.links = scene.links;
    report.drawn_beyond_states = scene.beyond;
    report.places_drawn = scene.places;
    report.obstacles_drawn = scene.obstacles;

    step('A click sends');
    // A click sends the leader there.
    const box = await (await page.$("canvas.scene")).boundingBox();
    const click = { x: box.x + box.width * 0.75, y: box.y + box.height * 0.3 };
    const target = await page.evaluate((x, y) => window.formationView.toWorld(x, y), click.x - box.x, click.y - box.y);
    await page.mouse.click(click.x, click.y);
    await new Promise((r) => setTimeout(r, 500));
    report.clicked_world = target;
    report.leader_after_click = (await api(`v1/sessions/${id}/leader`)).mode;

    step('Pause from the view');
    // Pause from the view; the server says paused; a step moves one tick; resume.
    await page.click("button.pause");
    report.status_after_pause = await until(async () => ((await api(`v1/sessions/${id}`)).status === "paused" ? "paused" : null)) ?? (await api(`v1/sessions/${id}`)).status;
    const before = (await api(`v1/sessions/${id}`)).tick;
    await page.click("button.step");
    await sleep(500);
    report.ticks_stepped = (await api(`v1/sessions/${id}`)).tick - before;
    await page.click("button.pause");
    report.status_after_resume = await until(async () => ((await api(`v1/sessions/${id}`)).status === "running" ? "running" : null)) ?? "still paused";

    const screen = (x, y) => page.evaluate((x, y) => window.formationView.toScreen(x, y), x, y);
    const at = async (x, y) => {
      const [sx, sy] = await screen(x, y);
      return { x: box.x + sx, y: box.y + sy };
    };
    const drag = async (from, to) => {
      await page.mouse.move(from.x, from.y);
      await page.mouse.down();
      for (let i = 1; i <= 8; i++) await page.mouse.move(from.x + ((to.x - from.x) * i) / 8, from.y + ((to.y - from.y) * i) / 8);
      await page.mouse.up();
    };
    await page.evaluate(() => (document.querySelector("input.follow").checked = false));

    step('The arrow keys');
    // The arrow keys drive the leader; letting go stops it.
    await page.keyboard.down("ArrowRight");
    report.leader_while_key = await until(async () => {
      const m = (await api(`v1/sessions/${id}/leader`)).mode;
      return m.mode === "velocity" ? m : null;
    });
    await page.keyboard.up("ArrowRight");
    report.leader_after_key = await until(async () => {
      const m = (await api(`v1/sessions/${id}/leader`)).mode;
      return m.mode === "hold" ? m : null;
    });

    step('Dragging the leader');
    // Dragging the leader sends it where it is dropped.
    const leader = (await api(`v1/sessions/${id}/leader`)).position;
    const from = await at(leader.x, leader.y);
    const to = { x: from.x - 120, y: from.y + 60 };
    await drag(from, to);
    report.dropped_world = await page.evaluate((x, y) => window.formationView.toWorld(x, y), to.x - box.x, to.y - box.y);
    await sleep(400);
    report.leader_after_drag = (await api(`v1/sessions/${id}/leader`)).mode;

    step('Drawing a rectangle');
    // Drawing a rectangle adds that obstacle.
    const obstaclesBefore = await api(`v1/sessions/${id}/obstacles`);
    await page.click("button.tool-rectangle");
    const a = { x: box.x + box.width * 0.2, y: box.y + box.height * 0.2 };
    const b = { x: a.x + 100, y: a.y + 50 };
    const wa = await page.evaluate((x, y) => window.formationView.toWorld(x, y), a.x - box.x, a.y - box.y);
    const wb = await page.evaluate((x, y) => window.formationView.toWorld(x, y), b.x - box.x, b.y - box.y);
    await drag(a, b);
    const added = await until(async () => {
      const now = await api(`v1/sessions/${id}/obstacles`);
      return now.find((o) => !obstaclesBefore.some((p) => p.id === o.id));
    });
    report.drawn_rectangle = { drawn_from: wa, drawn_to: wb, added };

    step('Dragging it moves');
    // Dragging it moves it.
    await page.click("button.tool-pointer");
    if (added) {
      const c = await at(added.center.x, added.center.y);
      await drag(c, { x: c.x + 80, y: c.y });
      report.moved_rectangle = await until(async () => {
        const o = (await api(`v1/sessions/${id}/obstacles`)).find((o) => o.id === added.id);
        return o && Math.abs(o.center.x - added.center.x) > 1e-6 ? o : null;
      });
      report.move_expected_dx = 80 / (await page.evaluate(() => window.formationView.view.scale));
      // Selected by a click, deleted with the Delete key.
      const m = report.moved_rectangle ?? added;
      const c2 = await at(m.center.x, m.center.y);
      await page.mouse.click(c2.x, c2.y);
      // That click also sent the leader nowhere: it selected the obstacle.
      await page.keyboard.press("Delete");
      report.rectangle_deleted = !!(await until(async () => !(await api(`v1/sessions/${id}/obstacles`)).some((o) => o.id === added.id)));
    }

    step("Drawing a circle and a polygon");
    // A circle dragged from its centre; a polygon clicked vertex by vertex.
    const toWorld = (p) => page.evaluate((x, y) => window.formationView.toWorld(x, y), p.x - box.x, p.y - box.y);
    const newObstacle = async (before) =>
      until(async () => (await api(`v1/sessions/${id}/obstacles`)).find((o) => !before.some((p) => p.id === o.id)));
    let known = await api(`v1/sessions/${id}/obstacles`);
    await page.click("button.tool-circle");
    const cc = { x: box.x + box.width * 0.25, y: box.y + box.height * 0.75 };
    await drag(cc, { x: cc.x + 30, y: cc.y + 40 });
    report.drawn_circle = { center: await toWorld(cc), radius_px: 50, scale: await page.evaluate(() => window.formationView.view.scale), added: await newObstacle(known) };
    known = await api(`v1/sessions/${id}/obstacles`);
    await page.click("button.tool-polygon");
    const corners = [{ x: box.x + box.width * 0.4, y: box.y + box.height * 0.8 }, { x: box.x + box.width * 0.48, y: box.y + box.height * 0.8 }, { x: box.x + box.width * 0.44, y: box.y + box.height * 0.7 }];
    for (const c of corners) await page.mouse.click(c.x, c.y);
    await page.keyboard.press("Enter");
    report.drawn_polygon = { clicked: await Promise.all(corners.map(toWorld)), added: await newObstacle(known) };

    step("Drawing a path");
    // A path of waypoints, once (the loop switched off).
    await page.click("input.loop-path");
    await page.click("button.tool-path");
    const stops = [{ x: box.x + box.width * 0.55, y: box.y + box.height * 0.4 }, { x: box.x + box.width * 0.65, y: box.y + box.height * 0.45 }];
    for (const c of stops) await page.mouse.click(c.x, c.y);
    await page.keyboard.press("Enter");
    report.drawn_path = {
      clicked: await Promise.all(stops.map(toWorld)),
      mode: await until(async () => {
        const m = (await api(`v1/sessions/${id}/leader`)).mode;
        return m.mode === "path" && m.waypoints.length === 2 ? m : null;
      }),
    };
    await page.click("button.tool-pointer");

    step("The dead-man on losing focus");
    // Held keys count for nothing once the page loses focus.
    await page.keyboard.down("ArrowUp");
    report.leader_before_blur = await until(async () => {
      const m = (await api(`v1/sessions/${id}/leader`)).mode;
      return m.mode === "velocity" ? m : null;
    });
    await page.evaluate(() => window.dispatchEvent(new Event("blur")));
    report.leader_after_blur = await until(async () => {
      const m = (await api(`v1/sessions/${id}/leader`)).mode;
      return m.mode === "hold" ? m : null;
    });
    await page.keyboard.up("ArrowUp");

    step("A gamepad");
    // The browser's Gamepad API, given a stick pushed half right, then let go.
    await page.evaluate(() => {
      window.__pad = { connected: true, axes: [0.5, 0, 0, 0], buttons: [] };
      navigator.getGamepads = () => [window.__pad];
    });
    report.leader_with_pad = await until(async () => {
      const m = (await api(`v1/sessions/${id}/leader`)).mode;
      return m.mode === "velocity" ? m : null;
    });
    await page.evaluate(() => (window.__pad.axes = [0, 0, 0, 0]));
    report.leader_pad_released = await until(async () => {
      const m = (await api(`v1/sessions/${id}/leader`)).mode;
      return m.mode === "hold" ? m : null;
    });
    report.max_speed = (await describe(id)).leader_limits.max_speed;

    step("The plots");
    // The plots scroll with the session, and hovering a vehicle plots its own error.
    const plotted = () =>
      page.evaluate(() => {
        const v = window.formationView;
        const painted = (c) => {
          const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
          let n = 0;
          for (let i = 3; i < d.length; i += 4) n += d[i] > 0;
          return n;
        };
        return { last_time: v.history.at(-1)[0], points: v.history.length, painted: [painted(v.plot), painted(v.plot2)], hovered: v.plotted?.vehicle ?? null };
      });
    const plotA = await plotted();
    await sleep(1000);
    const plotB = await plotted();
    // Paused, so that the vehicle stays under the pointer however slow the machine.
    await fetch(new URL(`v1/sessions/${id}`, base), { method: "PATCH", headers: { "content-type": "application/json" }, body: JSON.stringify({ paused: true }) });
    await until(() => page.evaluate(() => window.formationView.paused));
    await sleep(300);
    const some = (await api(`v1/sessions/${id}/state`)).vehicles.length - 1;
    const [hx, hy] = await page.evaluate((i) => { const d = window.formationView.drawnVehicles[i]; return window.formationView.toScreen(d.x, d.y); }, some);
    await page.mouse.move(box.x + hx, box.y + hy);
    await sleep(300);
    plotB.hovered = (await plotted()).hovered;
    report.plots = { before: plotA, after: plotB, hovered_vehicle: some };
    await page.mouse.move(box.x + 5, box.y + 5);
    await fetch(new URL(`v1/sessions/${id}`, base), { method: "PATCH", headers: { "content-type": "application/json" }, body: JSON.stringify({ paused: false }) });
    await until(async () => (await api(`v1/sessions/${id}`)).status === "running");

    step('A second page');
    // A second page on the same session sees the first one's commands.
    const other = await browser.newPage();
    const collectOther = await recordTraffic(other, traffic);
    other.on("pageerror", (e) => report.console_errors.push(String(e)));
    await other.goto(`${base}#/sessions/${id}`, { waitUntil: "domcontentloaded" });
    await other.waitForFunction(() => window.formationView?.drawn?.vehicles > 0, { timeout: 10000 });

    step('A gain changed');
    // A gain changed on the first page reaches the session and the second page.
    // The slider moved to a value and let go (a range input's change).
    const setControl = (selector, value) =>
      page.$eval(selector, (e, v) => {
        e.value = v;
        e.dispatchEvent(new Event("input", { bubbles: true }));
        e.dispatchEvent(new Event("change", { bubbles: true }));
      }, value);
    await setControl("[data-setting=k_vl] input[type=range]", "0.0234");
    report.k_vl_after = await until(async () => {
      const g = (await describe(id)).gains.k_vl;
      return Math.abs(g - 0.0234) < 1e-12 ? g : null;
    });
    report.k_vl_on_the_other_page = await until(async () => {
      const v = await other.$eval('[data-setting=k_vl] input[type=number]', (e) => Number(e.value));
      return Math.abs(v - 0.0234) < 1e-12 ? v : null;
    });
    step('A bad value');
    // A bad value shows the server's error beside the control.
    await setControl("[data-setting=k_vl] input[type=number]", "-1");
    report.k_vl_error = await until(() => page.$eval("[data-setting=k_vl] .error", (e) => e.textContent));
    report.k_vl_kept = (await describe(id)).gains.k_vl;
    step("The vehicles' push");
    // The push's switch and range are controls like any gain.
    await page.$eval("[data-setting=vehicle_repulsion] input[type=checkbox]", (e) => {
      e.checked = true;
      e.dispatchEvent(new Event("change", { bubbles: true }));
    });
    report.push_after = await until(async () => ((await describe(id)).gains.vehicle_repulsion === true ? true : null));
    report.push_on_the_other_page = await until(() =>
      other.$eval("[data-setting=vehicle_repulsion] input[type=checkbox]", (e) => (e.checked ? true : null)));
    await setControl("[data-setting=vehicle_range] input[type=number]", "1.75");
    report.range_after = await until(async () => {
      const r = (await describe(id)).gains.vehicle_range;
      return r === 1.75 ? r : null;
    });
    await setControl("[data-setting=vehicle_range] input[type=number]", "-2");
    report.range_error = await until(() => page.$eval("[data-setting=vehicle_range] .error", (e) => e.textContent || null));
    report.range_kept = (await describe(id)).gains.vehicle_range;
    step("The first page's leader");
    // The first page's leader command, seen by the second.
    const previous = (await api(`v1/sessions/${id}/leader`)).mode.target;
    await page.mouse.click(box.x + box.width * 0.6, box.y + box.height * 0.6);
    report.api_leader = (await until(async () => {
      const m = (await api(`v1/sessions/${id}/leader`)).mode;
      return m.target && (m.target.x !== previous?.x || m.target.y !== previous?.y) ? m : null;
    }))?.target;
    report.other_page_leader = await until(() =>
      other.evaluate((t) => {
        const m = window.formationView.leader?.mode;
        return m?.mode === "go_to" && t && m.target.x === t.x && m.target.y === t.y ? m.target : null;
      }, report.api_leader),
    );
    await collectOther();
    await collect();
    await other.close();
  }
  report.traffic = {
    http: traffic.http.length,
    sent: [...new Set(traffic.sent.map((m) => m.type))].sort(),
    received: [...new Set(traffic.received.map((m) => m.type))].sort(),
  };
  report.contract_problems = check(traffic);
  return report;
});
