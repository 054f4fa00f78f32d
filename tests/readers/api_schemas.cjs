// The contracts in api/ as checks: every HTTP body the dashboard sends and
// receives against api/openapi.json, every WebSocket message against
// api/ws/*.schema.json, with Ajv (JSON Schema 2020-12). A browser script
// collects the traffic; `check(traffic)` lists what does not conform.
"use strict";

const fs = require("fs");
const path = require("path");
const Ajv2020 = require("ajv/dist/2020");

const apiDir = path.join(__dirname, "..", "..", "api");
const read = (f) => JSON.parse(fs.readFileSync(path.join(apiDir, f), "utf8"));

// OpenAPI's own words (`example`) and our number formats (uint64, double)
// are annotations here, not assertions.
const ajv = new Ajv2020({ strict: false, validateFormats: false, allErrors: false });
const openapi = read("openapi.json");
ajv.addSchema(openapi, "openapi.json");
const clientMessage = ajv.compile(read("ws/client-message.schema.json"));
const serverMessage = ajv.compile(read("ws/server-message.schema.json"));

/** `/v1/sessions/7/leader` → the template `/v1/sessions/{id}/leader`. */
function route(p) {
  const parts = p.split("/");
  return Object.keys(openapi.paths).find((t) => {
    const ts = t.split("/");
    return ts.length === parts.length && ts.every((s, i) => s.startsWith("{") || s === parts[i]);
  });
}

const pointer = (...keys) => "openapi.json#/" + keys.map((k) => String(k).replace(/~/g, "~0").replace(/\//g, "~1")).join("/");

function validator(ref) {
  return ajv.getSchema(ref) ?? (ajv.addSchema({ $ref: ref }, ref + "$"), ajv.getSchema(ref + "$"));
}

/** What of the collected traffic breaks the contract: a list of strings, empty when all conforms. */
function check({ http = [], sent = [], received = [] }) {
  const problems = [];
  const fail = (what, v) => problems.push(`${what}: ${ajv.errorsText(v.errors)}`);
  for (const h of http) {
    const t = route(h.path);
    const op = t && openapi.paths[t][h.method.toLowerCase()];
    if (!op) {
      problems.push(`${h.method} ${h.path}: not in api/openapi.json`);
      continue;
    }
    if (h.request !== undefined) {
      if (!op.requestBody) problems.push(`${h.method} ${t}: sent a body, takes none`);
      else {
        const v = validator(pointer("paths", t, h.method.toLowerCase(), "requestBody", "content", "application/json", "schema"));
        if (!v(h.request)) fail(`${h.method} ${t} request`, v);
      }
    }
    const response = op.responses[String(h.status)];
    if (!response) problems.push(`${h.method} ${t}: answered ${h.status}, not documented`);
    else if (h.response !== undefined && response.content?.["application/json"]) {
      const v = validator(pointer("paths", t, h.method.toLowerCase(), "responses", String(h.status), "content", "application/json", "schema"));
      if (!v(h.response)) fail(`${h.method} ${t} ${h.status} response`, v);
    }
  }
  for (const m of sent) if (!clientMessage(m)) fail(`sent ${m.type}`, clientMessage);
  for (const m of received) if (!serverMessage(m)) fail(`received ${m.type}`, serverMessage);
  return problems;
}

module.exports = { check };
