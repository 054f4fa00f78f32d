// One session's WebSocket, off the page's main thread: a state of 10,000
// vehicles is 2.5 MB of JSON, and parsing it where the view draws would
// cost the view its frames. Here the socket is opened (and opened again
// after a drop, with a growing pause), each message parsed, and a state's
// vehicles packed into one Float64Array that moves to the page without a
// copy. The page's side is `Stream` in api.js; the protocol between the
// two is private to them.
//
// page → worker: {open: url} | {send: text} | {close: true}
// worker → page: {status, detail} | {message} | {state, packed}
"use strict";

/** The numbers packed per vehicle, in this order (api.js unpacks them). */
const FIELDS = 8; // x, y, theta, handle.x, handle.y, error, clearance (NaN: none), status (0 ok, 1 other)

let ws = null;
let url = null;
let closed = false;
let retry = 250;

function open() {
  ws = new WebSocket(url);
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

function receive(text) {
  const m = JSON.parse(text);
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
