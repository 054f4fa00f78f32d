// Drives a session's Foxglove WebSocket with FoxgloveClient from npm
// @foxglove/ws-protocol (the client library Foxglove publishes), checks
// what it sees against the session as our HTTP API gives it, and prints a
// JSON report. Run by tests/foxglove.rs:
//
//   node foxglove_client.cjs http://HOST:PORT SESSION live
//   node foxglove_client.cjs http://HOST:PORT SESSION slow
//   node foxglove_client.cjs http://HOST:PORT SESSION many
//
// Any failed check exits 1 with the reason on stderr.
"use strict";
const assert = require("node:assert/strict");
const { isDeepStrictEqual } = require("node:util");
const WebSocket = require("ws");
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const foxglove = require("@foxglove/schemas/jsonschema");
const Ajv = require("ajv");

const [base, sessionArg, scenario] = process.argv.slice(2);
const session = Number(sessionArg);
const wsUrl = `${base.replace(/^http/, "ws")}/v1/sessions/${session}/foxglove`;
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
const report = {};

async function api(method, path, body) {
  const res = await fetch(`${base}${path}`, {
    method,
    headers: body ? { "content-type": "application/json" } : {},
    body: body ? JSON.stringify(body) : undefined,
  });
  const text = await res.text();
  return { status: res.status, body: text ? JSON.parse(text) : null };
}

/** Waits until `pred()` is truthy, or fails after `ms` with `what`. */
async function until(what, pred, ms = 5000) {
  const end = Date.now() + ms;
  for (;;) {
    const v = await pred();
    if (v) return v;
    if (Date.now() > end) throw new Error(`timed out waiting for ${what}`);
    await sleep(20);
  }
}

/** A FoxgloveClient with everything it receives kept. */
function connect(protocol = FoxgloveClient.SUPPORTED_SUBPROTOCOL) {
  const ws = new WebSocket(wsUrl, [protocol]);
  const client = new FoxgloveClient({ ws });
  const seen = {
    ws,
    client,
    serverInfo: null,
    channels: [],
    statuses: [],
    removed: [],
    times: [],
    params: [],
    messages: [], // { sub, topic, timestamp, data, at }
    subs: new Map(), // subscription id -> topic
  };
  client.on("serverInfo", (i) => (seen.serverInfo = i));
  client.on("advertise", (chs) => seen.channels.push(...chs));
  client.on("status", (s) => seen.statuses.push(s));
  client.on("removeStatus", (r) => seen.removed.push(...r.statusIds));
  client.on("time", (t) => seen.times.push(t.timestamp));
  client.on("parameterValues", (p) => seen.params.push(p));
  client.on("message", (m) => {
    const data = JSON.parse(new TextDecoder().decode(m.data));
    seen.messages.push({ sub: m.subscriptionId, topic: seen.subs.get(m.subscriptionId), timestamp: m.timestamp, data, at: Date.now() });
  });
  seen.subscribe = (topic) => {
    const ch = seen.channels.find((c) => c.topic === topic);
    assert.ok(ch, `${topic} is advertised`);
    const id = client.subscribe(ch.id);
    seen.subs.set(id, topic);
    return id;
  };
  seen.last = (topic) => [...seen.messages].reverse().find((m) => m.topic === topic);
  seen.after = (topic, t) => seen.messages.filter((m) => m.topic === topic && m.at > t);
  seen.statusSince = (n, level) => seen.statuses.slice(n).filter((s) => level === undefined || s.level === level);
  return seen;
}

async function opened(seen) {
  await until("serverInfo and advertise", () => seen.serverInfo && seen.channels.length > 0);
  return seen;
}

/** Publishes JSON on a client channel. */
function publish(seen, channel, msg) {
  seen.client.sendMessage(channel, new TextEncoder().encode(JSON.stringify(msg)));
}

async function live() {
  // --- Negotiation: both names of the subprotocol; none is refused.
  const sdk = new WebSocket(wsUrl, ["foxglove.sdk.v1"]);
  await new Promise((ok, fail) => (sdk.on("open", ok), sdk.on("error", fail)));
  assert.equal(sdk.protocol, "foxglove.sdk.v1");
  sdk.close();
  const plain = new WebSocket(wsUrl);
  const refused = await new Promise((ok) => {
    plain.on("unexpected-response", (_req, res) => ok(res.statusCode));
    plain.on("open", () => ok("opened"));
    plain.on("error", () => {});
  });
  assert.equal(refused, 400, "a client that offers no Foxglove subprotocol is refused");

  const a = await opened(connect());
  assert.equal(a.ws.protocol, "foxglove.websocket.v1");
  // --- Capabilities.
  const info = a.serverInfo;
  for (const c of ["clientPublish", "parameters", "parametersSubscribe", "time"]) assert.ok(info.capabilities.includes(c), c);
  assert.deepEqual(info.supportedEncodings, ["json"]);
  assert.ok(info.metadata.ROS_DISTRO, "ROS_DISTRO set, so that Studio shows its publish tools");
  report.serverInfo = info;

  // --- Advertise: the recording's channels, with Foxglove's own schemas.
  const topics = a.channels.map((c) => c.topic).sort();
  assert.deepEqual(topics, ["/events", "/events/log", "/leader", "/metrics", "/scene", "/tf", "/vehicles"]);
  for (const c of a.channels) {
    assert.equal(c.encoding, "json");
    assert.equal(c.schemaEncoding, "jsonschema");
    const schema = JSON.parse(c.schema);
    if (c.schemaName.startsWith("foxglove.")) {
      assert.ok(isDeepStrictEqual(schema, foxglove[c.schemaName.slice(9)]), `${c.topic} carries the official ${c.schemaName}`);
    }
  }
  report.channels = a.channels.map((c) => ({ topic: c.topic, schemaName: c.schemaName }));

  // --- Subscribe and data.
  const vehiclesSub = a.subscribe("/vehicles");
  a.subscribe("/scene");
  a.subscribe("/tf");
  a.subscribe("/events");
  a.subscribe("/leader");
  await until("/vehicles, /scene and /tf data", () => a.last("/vehicles") && a.last("/scene") && a.last("/tf"));
  await sleep(500);
  const v = a.last("/vehicles");
  const s0 = (await api("GET", `/v1/sessions/${session}`)).body;
  assert.equal(v.data.vehicles.length, s0.vehicles);
  const official = new Ajv({ strict: false, logger: false });
  const sceneOk = official.compile(foxglove.SceneUpdate);
  const tfOk = official.compile(foxglove.FrameTransforms);
  const scenes = a.messages.filter((m) => m.topic === "/scene");
  assert.ok(scenes.every((m) => sceneOk(m.data)), "every /scene message is a valid foxglove.SceneUpdate");
  assert.ok(a.messages.filter((m) => m.topic === "/tf").every((m) => tfOk(m.data)), "every /tf is a valid foxglove.FrameTransforms");
  const ids = new Set(scenes.flatMap((m) => m.data.entities.map((e) => e.id)));
  for (let i = 0; i < s0.vehicles; i++) assert.ok(ids.has(`vehicle-${i}`), `vehicle-${i} in the scene`);
  assert.ok([...ids].some((id) => id.startsWith("obstacle-")), "the obstacles are drawn for a new subscriber");
  const frames = new Set(a.last("/tf").data.transforms.map((t) => t.child_frame_id));
  assert.ok(frames.has("leader") && frames.has("vehicle-0"));
  // Log times: in order, the session's clock (start + sim time), and the
  // time messages say the same.
  const vs = a.messages.filter((m) => m.topic === "/vehicles");
  for (let i = 1; i < vs.length; i++) assert.ok(vs[i].timestamp >= vs[i - 1].timestamp, "log times in order");
  const start = BigInt(s0.created_at_ms) * 1000000n;
  const simNs = BigInt(Math.round(v.data.sim_time * 1e9));
  const off = v.timestamp - start - simNs;
  assert.ok(off > -5000000000n && off < 5000000000n, `log time is the session's start plus sim time (off by ${off} ns)`);
  assert.ok(a.times.some((t) => t === v.timestamp), "a time message with each state's log time");
  report.data = { vehicles: vs.length, scenes: scenes.length, times: a.times.length };

  // --- Unsubscribe.
  a.client.unsubscribe(vehiclesSub);
  await sleep(300);
  const cut = Date.now();
  await sleep(700);
  assert.equal(a.after("/vehicles", cut).length, 0, "no /vehicles after unsubscribing");
  assert.ok(a.after("/tf", cut).length > 0, "the other subscriptions go on");

  // --- Teleop: a twist moves the leader within a tick; the dead-man stops it.
  const cmd = a.client.advertise({ topic: "/cmd_vel", encoding: "json", schemaName: "geometry_msgs/Twist" });
  await sleep(100);
  const tickBefore = a.last("/leader") && a.last("/tf");
  const lastState = (await api("GET", `/v1/sessions/${session}`)).body.tick;
  const twist = { linear: { x: 1, y: 0, z: 0 }, angular: { x: 0, y: 0, z: 0 } };
  const evStart = a.messages.length;
  publish(a, cmd, twist);
  const started = await until("the twist's leader_mode event", () =>
    a.messages.slice(evStart).find((m) => m.topic === "/events" && m.data.kind === "leader_mode" && m.data.source === "foxglove"),
  );
  const mode = JSON.parse(started.data.detail).mode;
  assert.equal(mode.mode, "twist");
  assert.deepEqual(mode.linear, { x: 1, y: 0 });
  assert.ok(started.data.tick <= lastState + 3, `the twist took effect at tick ${started.data.tick}, asked at ${lastState}`);
  // Held at 10 Hz for 1.5 s, then released (nothing sent, as Studio does).
  for (let i = 0; i < 15; i++) {
    await sleep(100);
    publish(a, cmd, twist);
  }
  const released = Date.now();
  const moving = (await api("GET", `/v1/sessions/${session}/leader`)).body;
  assert.equal(moving.mode.mode, "twist");
  assert.ok(Math.hypot(moving.velocity.x, moving.velocity.y) > 0.2, `the leader moves: ${JSON.stringify(moving.velocity)}`);
  const stop = await until(
    "the dead-man's hold",
    () => a.messages.find((m) => m.topic === "/events" && m.at >= released && m.data.kind === "leader_mode" && JSON.parse(m.data.detail).mode.mode === "hold"),
    4000,
  );
  const after = stop.at - released;
  assert.ok(after >= 350 && after <= 1500, `stopped ${after} ms after the last twist (twice the interval, at least 0.5 s)`);
  assert.equal(stop.data.source, "foxglove");
  report.teleop = { tookEffectAtTick: started.data.tick, askedAtTick: lastState, stoppedAfterMs: after, speedWhileHeld: Math.hypot(moving.velocity.x, moving.velocity.y) };
  void tickBefore;

  // --- Goal pose: the leader goes there.
  const goal = a.client.advertise({ topic: "/move_base_simple/goal", encoding: "json", schemaName: "geometry_msgs/PoseStamped" });
  await sleep(100);
  publish(a, goal, {
    header: { frame_id: "world", stamp: { sec: 1, nsec: 2 } },
    pose: { position: { x: 5, y: -3, z: 0 }, orientation: { x: 0, y: 0, z: 0, w: 1 } },
  });
  const going = await until("the leader going to the goal", async () => {
    const l = (await api("GET", `/v1/sessions/${session}/leader`)).body;
    return l.mode.mode === "go_to" && l;
  });
  assert.deepEqual(going.mode.target, { x: 5, y: -3 });

  // --- Clicked point: a small circular obstacle there, drawn in /scene.
  const point = a.client.advertise({ topic: "/clicked_point", encoding: "json", schemaName: "geometry_msgs/PointStamped" });
  await sleep(100);
  publish(a, point, { header: { frame_id: "world", stamp: { sec: 1, nsec: 2 } }, point: { x: 40, y: 40, z: 0 } });
  const added = await until("the clicked obstacle", async () => {
    const list = (await api("GET", `/v1/sessions/${session}/obstacles`)).body;
    const obstacles = Array.isArray(list) ? list : list.obstacles;
    return obstacles.find((o) => o.type === "circle" && o.center.x === 40 && o.center.y === 40);
  });
  assert.equal(added.radius, 1);
  await until("the clicked obstacle in /scene", () =>
    a.messages.some((m) => m.topic === "/scene" && m.data.entities.some((e) => e.id === `obstacle-${added.id}`)),
  );
  report.published = { goal: going.mode.target, obstacle: added };

  // --- Parameters: get, set, reject, follow.
  a.client.getParameters([], "get-all");
  const all = await until("parameterValues for get-all", () => a.params.find((p) => p.id === "get-all"));
  const names = all.parameters.map((p) => p.name);
  for (const n of ["/gains/k_vl", "/gains/rotation", "/rate_hz", "/real_time_factor", "/paused"]) assert.ok(names.includes(n), n);
  const kvl = all.parameters.find((p) => p.name === "/gains/k_vl").value;
  a.client.setParameters([{ name: "/gains/k_vl", value: 0.05 }], "set-1");
  const set1 = await until("parameterValues for set-1", () => a.params.find((p) => p.id === "set-1"));
  assert.deepEqual(set1.parameters, [{ name: "/gains/k_vl", value: 0.05 }]);
  await until("the settings event", () =>
    a.messages.some((m) => m.topic === "/events" && m.data.kind === "settings" && m.data.source === "foxglove" && JSON.parse(m.data.detail).patch.gains.k_vl === 0.05),
  );
  // The vehicles' push: its switch and range set from Foxglove.
  for (const n of ["/gains/vehicle_repulsion", "/gains/k_vv", "/gains/vehicle_range", "/gains/vehicle_rotation"]) assert.ok(names.includes(n), n);
  assert.equal(all.parameters.find((p) => p.name === "/gains/vehicle_repulsion").value, false);
  a.client.setParameters([{ name: "/gains/vehicle_repulsion", value: true }, { name: "/gains/vehicle_range", value: 1.5 }], "set-push");
  const setPush = await until("parameterValues for set-push", () => a.params.find((p) => p.id === "set-push"));
  assert.deepEqual(
    Object.fromEntries(setPush.parameters.map((p) => [p.name, p.value])),
    { "/gains/vehicle_repulsion": true, "/gains/vehicle_range": 1.5 },
  );
  await until("the push's settings event", () =>
    a.messages.some((m) => m.topic === "/events" && m.data.kind === "settings" && m.data.source === "foxglove" && JSON.parse(m.data.detail).patch.gains.vehicle_repulsion === true),
  );
  // A bad value: a status error naming it, and nothing changed, not even
  // the good value sent with it.
  const n0 = a.statuses.length;
  a.client.setParameters([{ name: "/rate_hz", value: 20 }, { name: "/gains/k_vl", value: -1 }], "set-2");
  const set2 = await until("parameterValues for set-2", () => a.params.find((p) => p.id === "set-2"));
  const err = a.statusSince(n0, 2);
  assert.equal(err.length, 1, JSON.stringify(a.statusSince(n0)));
  assert.match(err[0].message, /\/gains\/k_vl/);
  assert.deepEqual(
    Object.fromEntries(set2.parameters.map((p) => [p.name, p.value])),
    { "/rate_hz": all.parameters.find((p) => p.name === "/rate_hz").value, "/gains/k_vl": 0.05 },
    "the values as they are: unchanged",
  );
  a.client.setParameters([{ name: "/gains/k_nope", value: 1 }], "set-3");
  await until("parameterValues for set-3", () => a.params.find((p) => p.id === "set-3"));
  assert.match(a.statusSince(n0, 2).at(-1).message, /k_nope/);
  // Followed: a change from elsewhere (our HTTP API) is pushed.
  a.client.subscribeParameterUpdates(["/paused"]);
  await sleep(100);
  assert.equal((await api("PATCH", `/v1/sessions/${session}`, { paused: true })).status, 200);
  const pushed = await until("the /paused update", () => a.params.find((p) => !p.id && p.parameters.some((x) => x.name === "/paused" && x.value === true)));
  assert.ok(pushed.parameters.every((x) => x.name === "/paused"), "only what is followed");
  assert.equal((await api("PATCH", `/v1/sessions/${session}`, { paused: false })).status, 200);
  report.parameters = { count: names.length, kvlBefore: kvl, kvlAfter: 0.05, rejected: err[0].message };

  // --- Bad messages: a status error each; the session and another client go on.
  const b = await opened(connect());
  b.subscribe("/metrics");
  await until("/metrics for the second client", () => b.last("/metrics"));
  const n1 = a.statuses.length;
  a.ws.send("this is not JSON");
  a.ws.send(JSON.stringify({ op: "subscribe", subscriptions: [{ id: 77, channelId: 999 }] }));
  a.ws.send(JSON.stringify({ op: "launchRockets" }));
  a.ws.send(JSON.stringify({ op: "setParameters", parameters: "all of them" }));
  a.ws.send(Buffer.from([1, 9, 9, 9, 9, 123]));
  a.ws.send(Buffer.from([7]));
  publish(a, cmd, { linear: { x: "fast" } });
  await until("seven status errors", () => a.statusSince(n1, 2).length >= 7);
  const errors = a.statusSince(n1, 2).map((s) => s.message);
  report.badMessages = errors;
  const cut2 = Date.now();
  await sleep(600);
  assert.ok(b.after("/metrics", cut2).length > 5, "the other client goes on");
  assert.ok(a.after("/tf", cut2).length > 5, "the client that sent them goes on");
  assert.equal((await api("GET", `/v1/sessions/${session}`)).body.status, "running");
  a.client.close();
  b.client.close();
}

/** The models beyond the paper as parameters, the links in /scene, and a
 * vehicle failed and recovered from a client channel. */
async function models() {
  const a = await opened(connect());
  a.subscribe("/scene");
  a.subscribe("/events");
  a.client.getParameters([], "get-all");
  const all = await until("parameterValues for get-all", () => a.params.find((p) => p.id === "get-all"));
  const value = (ps, n) => ps.parameters.find((p) => p.name === n)?.value;
  for (const n of ["/comm/on", "/comm/loss/model", "/comm/loss/p", "/comm/delay_steps/max", "/sensing/miss", "/actuation/max_wheel_speed"]) {
    assert.ok(all.parameters.some((p) => p.name === n), n);
  }
  assert.equal(value(all, "/comm/on"), false);
  assert.equal(value(all, "/comm/loss/model"), "none");
  assert.equal(value(all, "/actuation/wheel_base"), 0.5);

  // A field of a model that is off turns it on; its other fields stay.
  a.client.setParameters([{ name: "/comm/loss/p", value: 0.3 }, { name: "/comm/delay_steps/min", value: 2 }], "set-comm");
  const set = await until("parameterValues for set-comm", () => a.params.find((p) => p.id === "set-comm"));
  assert.deepEqual(Object.fromEntries(set.parameters.map((p) => [p.name, p.value])), { "/comm/loss/p": 0.3, "/comm/delay_steps/min": 2 });
  const event = await until("the models' settings event", () =>
    a.messages.find((m) => m.topic === "/events" && m.data.kind === "settings" && m.data.source === "foxglove" && JSON.parse(m.data.detail).patch.comm),
  );
  const comm = JSON.parse(event.data.detail).patch.comm;
  assert.deepEqual(comm.loss, { model: "bernoulli", p: 0.3 });
  assert.deepEqual(comm.delay_steps, 2);
  a.client.setParameters([{ name: "/actuation/max_wheel_speed", value: 0.8 }], "set-wheels");
  await until("parameterValues for set-wheels", () => a.params.find((p) => p.id === "set-wheels"));
  a.client.getParameters([], "get-again");
  const again = await until("parameterValues for get-again", () => a.params.find((p) => p.id === "get-again"));
  assert.equal(value(again, "/comm/loss/p"), 0.3, "the loss stays when the wheels are set");
  assert.equal(value(again, "/comm/delay_steps/max"), 2, "the delay's max followed its min");
  assert.equal(value(again, "/actuation/on"), true);

  // The links in /scene: solid while up, dashed while lost.
  const since = Date.now();
  const scene = await until("a /scene with a lost link dashed", () =>
    a.messages.find((m) => {
      const links = m.topic === "/scene" && m.at > since && m.data.entities.find((e) => e.id === "links");
      return links && links.lines.length === 2 && links.lines[1].points.length > 0 && m;
    }),
  );
  const [solid, dashed] = scene.data.entities.find((e) => e.id === "links").lines;
  assert.equal(solid.indices.length, 0, "the solid links are written point by point");
  assert.equal(solid.points.length % 2, 0);
  assert.equal(dashed.points.length % 2, 0);

  // A bad value: a status error naming the parameter, nothing changed.
  const n0 = a.statuses.length;
  a.client.setParameters([{ name: "/comm/loss/p", value: 1.5 }], "set-bad");
  await until("parameterValues for set-bad", () => a.params.find((p) => p.id === "set-bad"));
  const bad = a.statusSince(n0, 2);
  assert.equal(bad.length, 1, JSON.stringify(a.statusSince(n0)));
  assert.match(bad[0].message, /\/comm\/loss\/p/);

  // A vehicle failed from a client channel, seen through our API.
  const failure = a.client.advertise({ topic: "/failure", encoding: "json", schemaName: "formation.VehicleFailure" });
  await sleep(100);
  publish(a, failure, { vehicle: 1, failure: "silent" });
  const silent = await until("vehicle 1 silent", async () => {
    const s = (await api("GET", `/v1/sessions/${session}/state`)).body;
    return s.vehicles[1].status === "silent" && s;
  });
  assert.ok(silent.links.filter((l) => l.to === 1 || l.from === 1).every((l) => l.state === "down"), "a silent vehicle's links are down");
  const n1 = a.statuses.length;
  publish(a, failure, { vehicle: 99, failure: "stop" });
  publish(a, failure, { vehicle: 1, failure: "explode" });
  await until("two status errors", () => a.statusSince(n1, 2).length >= 2);
  const errors = a.statusSince(n1, 2).map((s) => s.message);
  assert.match(errors[0], /vehicle/);
  assert.match(errors[1], /failure/);
  publish(a, failure, { vehicle: 1, failure: null });
  await until("vehicle 1 recovered", async () => (await api("GET", `/v1/sessions/${session}/state`)).body.vehicles[1].status === "ok");

  // Off again: the links go back to the formation's one line.
  a.client.setParameters([{ name: "/comm/on", value: false }], "set-off");
  await until("parameterValues for set-off", () => a.params.find((p) => p.id === "set-off"));
  const off = Date.now();
  const plain = await until("a /scene with the plain links", () =>
    a.messages.find((m) => {
      const links = m.topic === "/scene" && m.at > off && m.data.entities.find((e) => e.id === "links");
      return links && links.lines.length === 1 && m;
    }),
  );
  assert.ok(plain.data.entities.find((e) => e.id === "links").lines[0].indices.length > 0);
  report.models = { parameters: all.parameters.length, dashedPoints: dashed.points.length, refused: bad[0].message, failureErrors: errors };
  a.client.close();
}

async function slow() {
  // A client that stops reading for a while: afterwards it gets the newest
  // states, not a backlog, and a status warning that it skipped some.
  const a = await opened(connect());
  a.subscribe("/scene");
  a.subscribe("/vehicles");
  await until("data", () => a.last("/vehicles"));
  const socket = a.ws._socket;
  socket.pause();
  await sleep(4000);
  const resumedAt = Date.now();
  socket.resume();
  const warning = await until("the skip warning", () => a.statuses.find((s) => s.level === 1 && /skipped/.test(s.message)), 15000);
  // The newest: within a couple of seconds of resuming, a state whose sim
  // time is that of the session now.
  await sleep(1500);
  const now = (await api("GET", `/v1/sessions/${session}`)).body;
  const last = a.last("/vehicles");
  assert.ok(now.sim_time - last.data.sim_time < 1.0, `the newest state: ${last.data.sim_time} against ${now.sim_time}`);
  report.slow = { warning: warning.message, resumedAfterMs: Date.now() - resumedAt, lagS: now.sim_time - last.data.sim_time };
  a.client.close();
}

async function many() {
  // Fifty clients of one session, each on every channel. They all see the
  // scene whole when they start and as the obstacles change, and the same
  // bytes as each other for the same state (the server encodes each once).
  const n = 50;
  const clients = [];
  for (let i = 0; i < n; i++) clients.push(await opened(connect()));
  for (const c of clients) for (const ch of c.channels) c.subscribe(ch.topic);
  const hasObstacle = (c, id) => c.messages.some((m) => m.topic === "/scene" && m.data.entities.some((e) => e.id === id));
  const before = (await api("GET", `/v1/sessions/${session}/obstacles`)).body;
  const first = (Array.isArray(before) ? before : before.obstacles)[0];
  await until("every client's whole scene", () => clients.every((c) => hasObstacle(c, `obstacle-${first.id}`)), 10000);
  await sleep(1500);
  // An obstacle added: in every client's scene; then removed: deleted from
  // every client's scene.
  const added = (await api("POST", `/v1/sessions/${session}/obstacles`, { type: "circle", center: { x: 30, y: 30 }, radius: 1 })).body.obstacle;
  await until("the added obstacle in every scene", () => clients.every((c) => hasObstacle(c, `obstacle-${added.id}`)), 10000);
  assert.equal((await api("DELETE", `/v1/sessions/${session}/obstacles/${added.id}`)).status, 200);
  const deleted = (c) => c.messages.some((m) => m.topic === "/scene" && m.data.deletions.some((d) => d.id === `obstacle-${added.id}`));
  await until("the removed obstacle deleted from every scene", () => clients.every(deleted), 10000);
  await sleep(500);
  for (const c of clients) c.ws.close();
  await sleep(300);
  // The same state's message on a channel is the same for every client,
  // but for /scene, which is steady or whole (and a client's deletions).
  const payloads = new Map(); // topic + log time -> set of payloads
  let received = 0;
  for (const c of clients) {
    for (const m of c.messages) {
      received++;
      const key = `${m.topic} ${m.timestamp}`;
      if (!payloads.has(key)) payloads.set(key, new Set());
      payloads.get(key).add(JSON.stringify(m.data));
    }
  }
  let distinct = 0;
  for (const [key, set] of payloads) {
    distinct += set.size;
    if (!key.startsWith("/scene") && !key.startsWith("/vehicles")) assert.equal(set.size, 1, `one ${key} for every client`);
    if (key.startsWith("/vehicles")) assert.ok(set.size <= 2, `${key} exact or rounded`);
  }
  const states = new Set(clients.flatMap((c) => c.messages.filter((m) => m.topic === "/tf").map((m) => m.timestamp))).size;
  report.many = { clients: n, received, distinct, states, perClient: Math.round(received / n) };
}

(async () => {
  if (scenario === "live") await live();
  else if (scenario === "slow") await slow();
  else if (scenario === "many") await many();
  else if (scenario === "models") await models();
  else throw new Error(`unknown scenario ${scenario}`);
  console.log(JSON.stringify(report, (_k, v) => (typeof v === "bigint" ? v.toString() : v)));
  process.exit(0);
})().catch((e) => {
  console.error(e && e.stack ? e.stack : String(e));
  process.exit(1);
});
