// The dashboard's one way to the server: the public HTTP API and our
// WebSocket (api/openapi.json, api/ws/), at URLs relative to the page, so
// that it works under a path prefix and over TLS alike.

/** An error body from the server: `{code, field, message}` and the status. */
export class ApiError extends Error {
  constructor(status, body) {
    super(body?.message ?? `HTTP ${status}`);
    this.status = status;
    this.code = body?.code ?? "http_error";
    this.field = body?.field ?? null;
  }
}

const TOKEN_KEY = "formation-token";

export class Api {
  /** @param {URL} base the folder the page was served from */
  constructor(base = new URL(".", location.href)) {
    this.base = base;
  }

  get token() {
    return sessionStorage.getItem(TOKEN_KEY);
  }

  /** Keeps a token for this tab only (sessionStorage), or forgets it. */
  set token(t) {
    if (t) sessionStorage.setItem(TOKEN_KEY, t);
    else sessionStorage.removeItem(TOKEN_KEY);
  }

  /** An absolute URL for an API path (`v1/sessions`), with the token when `withToken`. */
  url(path, withToken = false) {
    const u = new URL(path.replace(/^\//, ""), this.base);
    if (withToken && this.token) u.searchParams.set("access_token", this.token);
    return u;
  }

  async request(method, path, body) {
    const headers = {};
    if (body !== undefined) headers["content-type"] = "application/json";
    if (this.token) headers.authorization = `Bearer ${this.token}`;
    const r = await fetch(this.url(path), { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
    const text = await r.text();
    let parsed = null;
    if (text) {
      try {
        parsed = JSON.parse(text);
      } catch {
        parsed = { message: text };
      }
    }
    if (!r.ok) throw new ApiError(r.status, parsed);
    return parsed;
  }

  /** `{role, tokens_required}`: what this tab's token may do. */
  auth() { return this.request("GET", "v1/auth"); }
  presets() { return this.request("GET", "v1/presets"); }
  sessions() { return this.request("GET", "v1/sessions"); }
  session(id) { return this.request("GET", `v1/sessions/${id}`); }
  createSession(spec) { return this.request("POST", "v1/sessions", spec); }
  patchSession(id, patch) { return this.request("PATCH", `v1/sessions/${id}`, patch); }
  deleteSession(id) { return this.request("DELETE", `v1/sessions/${id}`); }
  state(id) { return this.request("GET", `v1/sessions/${id}/state`); }
  history(id) { return this.request("GET", `v1/sessions/${id}/history`); }
  /** The state of a past tick, with its obstacles then. */
  pastState(id, tick) { return this.request("GET", `v1/sessions/${id}/state?tick=${tick}&obstacles=true`); }
  seek(id, tick) { return this.request("POST", `v1/sessions/${id}/seek`, { tick }); }
  fork(id, body) { return this.request("POST", `v1/sessions/${id}/fork`, body); }
  advance(id, steps) { return this.request("POST", `v1/sessions/${id}/advance`, { steps }); }
  setLeader(id, mode) { return this.request("PUT", `v1/sessions/${id}/leader`, mode); }
  recordings() { return this.request("GET", "v1/recordings"); }
  experiments() { return this.request("GET", "v1/experiments"); }
  createExperiment(body) { return this.request("POST", "v1/experiments", body); }
  experimentResults(id) { return this.request("GET", `v1/experiments/${id}/results`); }
  runSession(id, run) { return this.request("POST", `v1/experiments/${id}/runs/${run}/session`, { record: false }); }

  /** A live stream of session `id`; see {@link Stream}. */
  stream(id, handlers) {
    return new Stream(this, id, handlers);
  }
}

/**
 * Our WebSocket to one session: the description, state frames and events,
 * and commands answered by request id. The socket lives in a worker
 * (stream-worker.js), which parses the messages off the main thread;
 * it reconnects by itself (with a growing pause) and says so through
 * `onStatus`.
 */
export class Stream {
  constructor(api, id, { onDescription, onState, onEvent, onStatus, frameRateHz = 25 } = {}) {
    this.api = api;
    this.id = id;
    this.handlers = { onDescription, onState, onEvent, onStatus };
    this.pending = new Map();
    this.nextRequest = 1;
    this.live = false;
    const u = api.url(`v1/sessions/${id}/ws`, true);
    u.protocol = u.protocol === "https:" ? "wss:" : "ws:";
    u.searchParams.set("frame_rate_hz", String(frameRateHz));
    // States as binary frames, read by the worker without parsing JSON.
    u.searchParams.set("encoding", "binary");
    this.worker = new Worker(new URL("./stream-worker.js", import.meta.url));
    this.worker.onmessage = ({ data }) => this.receive(data);
    this.worker.onerror = (e) => this.status("closed", e.message);
    this.worker.postMessage({ open: u.href });
  }

  receive(d) {
    if (d.status) return this.status(d.status, d.detail);
    if (d.state) {
      d.state.vehicles = unpack(d.packed, d.statuses);
      return this.handlers.onState?.(d.state);
    }
    const m = d.message;
    switch (m.type) {
      case "description": return this.handlers.onDescription?.(m);
      case "event": return this.handlers.onEvent?.(m);
      case "ack":
      case "error": {
        const p = this.pending.get(m.request_id);
        if (p) {
          this.pending.delete(m.request_id);
          if (m.type === "ack") p.resolve(m);
          else p.reject(new ApiError(400, m));
        }
        return;
      }
    }
  }

  status(s, detail) {
    this.live = s === "live";
    if (!this.live) {
      for (const [, p] of this.pending) p.reject(new ApiError(0, { code: "disconnected", message: "the connection closed" }));
      this.pending.clear();
    }
    this.handlers.onStatus?.(s, detail);
  }

  /** Sends a command; resolves with its ack, rejects with the server's error. */
  send(command) {
    if (!this.live) return Promise.reject(new ApiError(0, { code: "disconnected", message: "not connected" }));
    const request_id = this.nextRequest++;
    return new Promise((resolve, reject) => {
      this.pending.set(request_id, { resolve, reject });
      this.worker.postMessage({ send: JSON.stringify({ ...command, request_id }) });
    });
  }

  close() {
    this.worker.postMessage({ close: true });
    this.worker.terminate();
    this.live = false;
  }
}

/** A state's vehicles, as the worker packed them (8 numbers each). */
function unpack(p, statuses) {
  const n = p.length / 8;
  const vehicles = new Array(n);
  for (let i = 0, k = 0; i < n; i++, k += 8) {
    vehicles[i] = {
      x: p[k],
      y: p[k + 1],
      theta: p[k + 2],
      handle: { x: p[k + 3], y: p[k + 4] },
      error: p[k + 5],
      clearance: Number.isNaN(p[k + 6]) ? null : p[k + 6],
      status: statuses ? statuses[i] : "ok",
    };
  }
  return vehicles;
}
