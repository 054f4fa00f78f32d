// One session's WebSocket, off the page's main thread: a state of 10,000
// vehicles is 2.5 MB of JSON, and parsing it where the view draws would
// cost the view its frames. Here the socket is opened (and opened again
// after a drop, with a growing pause), each message parsed, and a state's
// vehicles packed into one Float64Array that moves to the page without a
// copy. States come as binary frames (`encoding=binary`, laid out in
// api/ws/state-frame-binary.md), read straight from the buffer; the
// leader's mode, which a binary frame carries only as a code, is kept from
// the description and the `leader_mode` events. The page's side is `Stream` in api.js; the protocol between the
// two is private to them.
//
// page → worker: {open: url} | {send: text} | {close: true}
// worker → page: {status, detail} | {message} | {state, packed}
"use strict";

/** The numbers packed per vehicle, in this order (api.js unpacks them). */
const FIELDS = 8; // x, y, theta, handle.x, handle.y, error, clearance (NaN: none), status (0 ok, 1 other)

let ws = null;
let url = null;
/** The leader's modes as the description and the `leader_mode` events
 * said, each with the tick it took effect at: a frame of an earlier tick
 * can arrive after the event of a command (the event is sent first). */
let leaderModes = [];
const MODES = ["hold", "go_to", "path", "velocity", "twist"];
const STATUSES = ["ok", "non_finite", "runaway", "stopped", "drifting", "silent"];
const LINK_STATES = ["up", "lost", "down"];
let closed = false;
let retry = 250;

function open() {
  ws = new WebSocket(url);
  ws.binaryType = "arraybuffer";
  post({ status: "connecting" });
  ws.onopen = () => {
    retry = 250;
    post({ status: "live" });
  };
  ws.onmessage = (m) => receive(m.data);
  ws.onclose = (e) => {
    if (closed) return;
    // The server refused us for good: an ended session, a forbidden token.
    if (e.code === 1008 || e.code === 4404) {
      post({ status: "closed", detail: e.reason });
      return;
    }
    post({ status: "reconnecting", detail: e.reason });
    setTimeout(() => !closed && open(), retry);
    retry = Math.min(retry * 2, 5000);
  };
}

function receive(data) {
  if (typeof data !== "string") return receiveBinary(data);
  const m = JSON.parse(data);
  if (m.type === "description") leaderModes = [{ tick: -Infinity, mode: m.leader.mode }];
  if (m.type === "event" && m.event.kind === "leader_mode") {
    leaderModes.push({ tick: m.tick, mode: m.event.mode });
    if (leaderModes.length > 8) leaderModes.shift();
  }
  if (m.type !== "state") return post({ message: m });
  const vs = m.vehicles;
  const packed = new Float64Array(vs.length * FIELDS);
  for (let i = 0, k = 0; i < vs.length; i++, k += FIELDS) {
    const v = vs[i];
    packed[k] = v.x;
    packed[k + 1] = v.y;
    packed[k + 2] = v.theta;
    packed[k + 3] = v.handle.x;
    packed[k + 4] = v.handle.y;
    packed[k + 5] = v.error;
    packed[k + 6] = v.clearance ?? NaN;
    packed[k + 7] = v.status === "ok" ? 0 : 1;
  }
  m.vehicles = null;
  self.postMessage({ state: m, packed, statuses: vs.some((v) => v.status !== "ok") ? vs.map((v) => v.status) : null }, [packed.buffer]);
}

/** A binary state frame: the header's numbers as the JSON frame names
 * them, the vehicles packed as for a JSON frame. */
function receiveBinary(buf) {
  const dv = new DataView(buf);
  if (buf.byteLength < 176 || dv.getUint32(0, true) !== 0x31545346) return; // "FST1"
  const header = dv.getUint32(4, true);
  const n = dv.getUint32(8, true);
  const stride = dv.getUint32(12, true);
  const f = (o) => dv.getFloat64(o, true);
  const u64 = (o) => Number(dv.getBigUint64(o, true));
  const orNull = (v) => (Number.isNaN(v) ? null : v);
  const flags = dv.getUint32(20, true);
  const code = dv.getUint32(96, true);
  const waypoint = dv.getUint32(100, true);
  const tick = u64(32);
  const kept = leaderModes.findLast((k) => k.tick <= tick)?.mode;
  const mode = kept?.mode === MODES[code] ? kept : { mode: MODES[code] };
  const state = {
    type: "state",
    session: u64(24),
    tick,
    sim_time: f(40),
    command_seq: u64(48),
    paused: (flags & 1) === 1,
    leader: {
      position: { x: f(56), y: f(64) },
      velocity: { x: f(72), y: f(80) },
      heading: f(88),
      mode,
      waypoint: waypoint === 0xffffffff ? null : waypoint,
      arrived: (flags & 2) === 2,
    },
    metrics: {
      formation_error_max: f(104),
      formation_error_rms: f(112),
      min_clearance: orNull(f(120)),
      min_clearance_run: orNull(f(128)),
      contacts: u64(136),
      vehicle_obstacle_contacts: u64(144),
      vehicle_vehicle_contacts: u64(152),
      active_contacts: u64(160),
      faulted: u64(168),
      failing: header >= 216 ? u64(176) : 0,
      failures: header >= 216 ? u64(184) : 0,
      link_delivery_ratio: header >= 216 ? orNull(f(192)) : null,
      link_mean_age: header >= 216 ? orNull(f(200)) : null,
    },
    vehicles: null,
  };
  // The links, after the vehicles and forces, while they are modelled.
  const links = header >= 216 ? dv.getUint32(208, true) : 0;
  if (links > 0) {
    const lstride = dv.getUint32(212, true);
    let o = header + n * (stride + dv.getUint32(16, true));
    state.links = [];
    for (let k = 0; k < links; k++, o += lstride) {
      const from = dv.getUint32(o + 4, true);
      state.links.push({
        to: dv.getUint32(o, true),
        from: from === 0xffffffff ? null : from,
        age: dv.getUint32(o + 8, true),
        state: LINK_STATES[dv.getUint32(o + 12, true)] ?? "down",
      });
    }
  }
  const packed = new Float64Array(n * FIELDS);
  let statuses = null;
  for (let i = 0, k = 0, o = header; i < n; i++, k += FIELDS, o += stride) {
    packed[k] = f(o);
    packed[k + 1] = f(o + 8);
    packed[k + 2] = f(o + 16);
    packed[k + 3] = f(o + 40);
    packed[k + 4] = f(o + 48);
    packed[k + 5] = f(o + 56);
    packed[k + 6] = f(o + 64);
    const s = dv.getUint32(o + 72, true);
    packed[k + 7] = s === 0 ? 0 : 1;
    if (s !== 0) {
      statuses ??= new Array(n).fill("ok");
      statuses[i] = STATUSES[s] ?? "runaway";
    }
  }
  self.postMessage({ state, packed, statuses }, [packed.buffer]);
}

function post(m) {
  self.postMessage(m);
}

self.onmessage = ({ data }) => {
  if (data.open) {
    url = data.open;
    closed = false;
    open();
  } else if (data.send !== undefined) {
    if (ws?.readyState === WebSocket.OPEN) ws.send(data.send);
  } else if (data.close) {
    closed = true;
    ws?.close();
  }
};
