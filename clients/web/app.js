// The dashboard: the sessions page (`#/`), a session's view
// (`#/sessions/ID`, or `#/sessions/ID/compare/OTHER` with another's
// vehicles as ghosts) and the experiments (`#/experiments`,
// `#/experiments/ID`, experiments.js), over the public API only (api.js).

import { Api, ApiError } from "./api.js";
import { el } from "./dom.js";
import { ExperimentsPage, ExperimentView } from "./experiments.js";
import { SessionView } from "./view.js";

const api = new Api(new URL("..", import.meta.url));
const app = document.getElementById("app");
const where = document.getElementById("where");
let current = null;

const fmt = (x, digits = 3) => (x === null || x === undefined ? "–" : Number(x).toFixed(digits));

/** What this tab's token may do: `viewer`, `operator` or `admin`. */
async function whoAmI() {
  try {
    return (await api.auth()).role;
  } catch (err) {
    if (err instanceof ApiError && err.status === 401) {
      askToken(api.token ? "That token is not one of this server's." : "This server needs a token.");
      return null;
    }
    return "viewer";
  }
}

async function route() {
  current?.close?.();
  current = null;
  app.replaceChildren();
  const role = await whoAmI();
  if (role === null) return;
  document.body.dataset.role = role;
  const m = location.hash.match(/^#\/sessions\/(\d+)(?:\/compare\/(\d+))?/);
  const x = location.hash.match(/^#\/experiments(?:\/(\d+))?/);
  if (m) {
    where.textContent = `session ${m[1]}`;
    current = new SessionView(api, Number(m[1]), app, { onAuth: askToken, role, compareWith: m[2] ? Number(m[2]) : null });
  } else if (x && x[1]) {
    where.textContent = `experiment ${x[1]}`;
    current = new ExperimentView(api, Number(x[1]), app, role, askToken);
  } else if (x) {
    where.textContent = "experiments";
    current = new ExperimentsPage(api, app, role, askToken);
  } else {
    where.textContent = "sessions";
    current = new SessionsPage(app, role);
  }
}

/** Asks for a token when the server wants one; kept for this tab only. */
function askToken(message) {
  if (document.getElementById("token-form")) return;
  const input = el("input", { type: "password", placeholder: "API token", size: 40, autocomplete: "off" });
  const form = el(
    "form",
    { id: "token-form", class: "inline", onsubmit: (e) => { e.preventDefault(); api.token = input.value.trim(); route(); } },
    el("span", { class: "error" }, message || "This server wants a token."),
    input,
    el("button", { type: "submit" }, "Use token"),
  );
  app.prepend(form);
}

class SessionsPage {
  constructor(root, role) {
    this.root = root;
    this.role = role;
    const admin = role === "admin";
    this.error = el("p", { class: "error" });
    this.sessionsBody = el("tbody");
    this.recordingsBody = el("tbody");
    // The newest running session, live, so that the first page shows
    // something moving; opened in full by its link.
    this.previewBox = el("section", { class: "preview", id: "live-preview" });
    root.append(
      this.previewBox,
      el("p", {}, el("a", { href: "#/experiments", id: "experiments-link" }, "Experiments"), ": a scenario over a grid of settings and seeds, stepped in batch"),
      el("h2", {}, "Sessions"),
      el("table", {}, el("thead", {}, el("tr", {}, ["id", "name", "status", "vehicles", "rate Hz", "× real time", "tick", "error max", "clearance", "clients", ""].map((h) => el("th", {}, h)))), this.sessionsBody),
      this.error,
      admin ? el("h2", {}, "New session") : null,
      admin ? this.createForm() : null,
      el("h2", {}, "Recordings"),
      el("table", {}, el("thead", {}, el("tr", {}, ["name", "session", "size", "length", "state", ""].map((h) => el("th", {}, h)))), this.recordingsBody),
    );
    this.timer = setInterval(() => this.refresh(), 1000);
    this.refresh();
  }

  close() {
    this.closed = true;
    clearInterval(this.timer);
    this.preview?.close();
  }

  /** Shows the newest running session live, if it is not shown already. */
  showPreview(sessions) {
    // A refresh that lands after the page was left shows nothing.
    if (this.closed) return;
    const running = sessions.filter((s) => s.status === "running");
    if (!running.length || (this.preview && sessions.some((s) => s.id === this.previewId && s.status === "running"))) return;
    const s = running.reduce((a, b) => (b.id > a.id ? b : a));
    this.preview?.close();
    this.previewId = s.id;
    const holder = el("div");
    this.previewBox.replaceChildren(
      el("h2", {}, "Live: ", el("a", { href: `#/sessions/${s.id}` }, `session ${s.id}`), s.name ? ` · ${s.name}` : ""),
      holder,
    );
    this.preview = new SessionView(api, s.id, holder, { onAuth: askToken, role: "viewer", compact: true });
  }

  createForm() {
    const preset = el("select", { name: "preset" });
    api.presets().then((ps) => preset.append(...ps.map((p) => el("option", { value: p.name, title: p.description }, p.name)))).catch(() => {});
    const num = (name, value, step = "any") => el("input", { type: "number", name, value, step });
    const seed = num("seed", 1, 1), rate = num("rate_hz", ""), rtf = num("real_time_factor", "");
    const paused = el("input", { type: "checkbox", name: "paused" });
    const record = el("input", { type: "checkbox", name: "record", checked: true });
    const spec = el("textarea", { name: "spec", placeholder: "…or paste a full spec (JSON) here; it is sent as is" });
    const message = el("span", { class: "error" });
    const submit = async (e) => {
      e.preventDefault();
      message.textContent = "";
      let body;
      if (spec.value.trim()) {
        try {
          body = JSON.parse(spec.value);
        } catch (err) {
          message.textContent = `not JSON: ${err.message}`;
          return;
        }
      } else {
        body = { preset: preset.value, seed: Number(seed.value), paused: paused.checked, record: record.checked };
        if (rate.value) body.rate_hz = Number(rate.value);
        if (rtf.value) body.real_time_factor = Number(rtf.value);
      }
      try {
        const s = await api.createSession(body);
        location.hash = `#/sessions/${s.id}`;
      } catch (err) {
        message.textContent = err.field ? `${err.field}: ${err.message}` : err.message;
      }
    };
    return el(
      "form",
      { class: "inline", onsubmit: submit },
      el("label", {}, "preset", preset),
      el("label", {}, "seed", seed),
      el("label", {}, "rate Hz", rate),
      el("label", {}, "× real time", rtf),
      el("label", {}, "paused", paused),
      el("label", {}, "record", record),
      el("button", { type: "submit" }, "Create"),
      message,
      spec,
    );
  }

  async refresh() {
    try {
      const [sessions, recordings] = await Promise.all([api.sessions(), api.recordings()]);
      this.error.textContent = "";
      this.sessionsBody.replaceChildren(...sessions.map((s) => this.sessionRow(s)));
      this.showPreview(sessions);
      this.recordingsBody.replaceChildren(...recordings.map((r) => this.recordingRow(r)));
    } catch (err) {
      if (err instanceof ApiError && err.status === 401) askToken(err.message);
      this.error.textContent = err.message;
    }
  }

  sessionRow(s) {
    const act = (label, f) => el("button", { onclick: async () => { try { await f(); this.refresh(); } catch (err) { this.error.textContent = err.message; } } }, label);
    const running = s.status === "running";
    return el(
      "tr",
      { "data-session": s.id },
      el("td", { class: "num" }, el("a", { href: `#/sessions/${s.id}` }, s.id)),
      el("td", {}, s.name ?? s.preset ?? ""),
      el("td", { class: `status-${s.status}` }, s.status),
      el("td", { class: "num" }, s.vehicles),
      el("td", { class: "num" }, s.rate_hz),
      el("td", { class: "num" }, s.unthrottled ? "max" : s.real_time_factor),
      el("td", { class: "num" }, s.tick),
      el("td", { class: "num" }, fmt(s.metrics?.formation_error_max)),
      el("td", { class: "num" }, fmt(s.metrics?.min_clearance)),
      el("td", { class: "num" }, s.clients),
      el(
        "td",
        {},
        el("a", { href: `#/sessions/${s.id}` }, "view"),
        " ",
        this.role !== "viewer" && (s.status === "running" || s.status === "paused") ? act(running ? "pause" : "resume", () => api.patchSession(s.id, { paused: running })) : null,
        " ",
        this.role === "admin" ? act("delete", () => api.deleteSession(s.id)) : null,
      ),
    );
  }

  recordingRow(r) {
    // A recording being written is served (as a snapshot) by its final name.
    const name = r.name.replace(/\.partial$/, "");
    const url = api.url(`v1/recordings/${encodeURIComponent(name)}`, true);
    const seconds = r.start_ns && r.end_ns ? (r.end_ns - r.start_ns) / 1e9 : null;
    const foxglove = new URL("https://app.foxglove.dev/~/view");
    foxglove.searchParams.set("ds", "remote-file");
    foxglove.searchParams.set("ds.url", url.href);
    return el(
      "tr",
      {},
      el("td", {}, r.name),
      el("td", { class: "num" }, r.session ?? ""),
      el("td", { class: "num" }, `${(r.size / 1e6).toFixed(2)} MB`),
      el("td", { class: "num" }, seconds === null ? "–" : `${seconds.toFixed(1)} s`),
      el("td", {}, r.state),
      el("td", {}, el("a", { href: url.href, download: name }, "download"), " ", el("a", { href: foxglove.href, target: "_blank", rel: "noopener" }, "open in Foxglove")),
    );
  }
}

/** A link that carries a token (`#access_token=…`, as the server prints
 * it on its first start): the token is kept for this tab, and taken out of
 * the address bar and the history. */
function takeCarriedToken() {
  const m = location.hash.match(/^#access_token=([^&]*)/);
  if (!m) return;
  api.token = decodeURIComponent(m[1]);
  history.replaceState(null, "", `${location.pathname}${location.search}#/`);
}

takeCarriedToken();
window.addEventListener("hashchange", () => {
  takeCarriedToken();
  route();
});
route();
