//! Every HTTP operation the document lists: its method, path, summary,
//! statuses, example body and query parameters, in the order listed.

use serde_json::{json, Value};

/// One documented operation.
pub struct Route {
    pub method: &'static str,
    /// With `{id}`, `{obstacle_id}` or `{name}` parameters.
    pub path: &'static str,
    pub summary: &'static str,
    /// The success status and its body.
    pub ok: u16,
    /// Error statuses the operation can answer with, besides 400, 413,
    /// 415, 429 and 500 which any operation with a body can.
    pub errors: &'static [u16],
    /// An example request body.
    pub example: Option<fn() -> Value>,
    /// `(name, type, description)` of query parameters.
    pub query: &'static [(&'static str, &'static str, &'static str)],
}

fn example_session() -> Value {
    json!({ "preset": "paper-fig6-diamond", "seed": 3, "rate_hz": 20, "real_time_factor": 5 })
}
fn example_patch() -> Value {
    json!({ "paused": true, "gains": { "k_vl": 0.02 } })
}
fn example_advance() -> Value {
    json!({ "steps": 10 })
}
fn example_leader() -> Value {
    json!({ "mode": "go_to", "target": { "x": 30.0, "y": 10.0 }, "speed": 0.8 })
}
fn example_obstacle() -> Value {
    json!({ "type": "circle", "center": { "x": 20.0, "y": 5.0 }, "radius": 2.0 })
}
fn example_experiment() -> Value {
    json!({
        "base": { "preset": "paper-fig8b-triangle" },
        "vary": { "params.gains.k_vl": { "from": 0.005, "to": 0.05, "count": 10 } },
        "seeds": 20,
        "until": 200
    })
}
fn example_seek() -> Value {
    json!({ "tick": 0 })
}
fn example_fork() -> Value {
    json!({ "tick": 0, "name": "what if the links were stiffer", "gains": { "k_iv": 0.5 } })
}
fn example_failure() -> Value {
    json!({ "failure": "silent" })
}
fn example_move() -> Value {
    json!({ "by": { "x": 1.0, "y": -0.5 } })
}

/// Every HTTP operation, in the order the document lists them.
pub const ROUTES: &[Route] = &[
    Route { method: "get", path: "/healthz", summary: "Liveness: 200 while serving, 503 while shutting down", ok: 200, errors: &[503], example: None, query: &[] },
    Route { method: "get", path: "/metrics", summary: "Prometheus text exposition", ok: 200, errors: &[], example: None, query: &[] },
    Route { method: "get", path: "/v1/presets", summary: "List the scenario presets", ok: 200, errors: &[], example: None, query: &[] },
    Route {
        method: "get",
        path: "/v1/cluster",
        summary: "The nodes of this server's cluster, with their capacity and sessions (none when it runs alone)",
        ok: 200,
        errors: &[401],
        example: None,
        query: &[],
    },
    Route {
        method: "get",
        path: "/v1/auth",
        summary: "The caller's role (viewer, operator or admin) and whether the server needs tokens",
        ok: 200,
        errors: &[401],
        example: None,
        query: &[],
    },
    Route {
        method: "get",
        path: "/v1/presets/{name}",
        summary: "A preset with its full spec, ready to POST to /v1/sessions",
        ok: 200,
        errors: &[404],
        example: None,
        query: &[("seed", "integer", "Seed for the preset's random parts (default 1)")],
    },
    Route { method: "get", path: "/v1/sessions", summary: "List the sessions", ok: 200, errors: &[], example: None, query: &[] },
    Route {
        method: "post",
        path: "/v1/sessions",
        summary: "Create a session from a preset with overrides, or from a full spec",
        ok: 201,
        errors: &[422, 503],
        example: Some(example_session),
        query: &[],
    },
    Route { method: "get", path: "/v1/sessions/{id}", summary: "A session's status, settings and metrics", ok: 200, errors: &[404], example: None, query: &[] },
    Route {
        method: "patch",
        path: "/v1/sessions/{id}",
        summary: "Change rate, real-time factor, gains, leader limits, name; pause or resume",
        ok: 200,
        errors: &[404, 409, 422, 503],
        example: Some(example_patch),
        query: &[],
    },
    Route { method: "delete", path: "/v1/sessions/{id}", summary: "End and remove a session", ok: 204, errors: &[404], example: None, query: &[] },
    Route {
        method: "post",
        path: "/v1/sessions/{id}/advance",
        summary: "Step a paused session by N steps or up to a sim time; answers when done",
        ok: 200,
        errors: &[404, 409, 422, 503],
        example: Some(example_advance),
        query: &[],
    },
    Route {
        method: "get",
        path: "/v1/sessions/{id}/state",
        summary: "The state of every vehicle, the leader and the metrics",
        ok: 200,
        errors: &[404, 409, 422, 503],
        example: None,
        query: &[
            ("forces", "boolean", "Include each vehicle's force breakdown (default false)"),
            ("obstacles", "boolean", "Include the obstacles at that tick (default false)"),
            ("tick", "integer", "A past tick within the session's history (`GET .../history`): its state bit for bit as the session had it; the latest when absent"),
        ],
    },
    Route {
        method: "get",
        path: "/v1/sessions/{id}/history",
        summary: "How far back the session's past reaches: first and last tick, keyframes, budget, and every command since with its tick",
        ok: 200,
        errors: &[404, 409, 503],
        example: None,
        query: &[],
    },
    Route {
        method: "post",
        path: "/v1/sessions/{id}/seek",
        summary: "Take the session back to a past tick to go on from there; the commands after it are dropped (an event says so)",
        ok: 200,
        errors: &[404, 409, 422, 503],
        example: Some(example_seek),
        query: &[],
    },
    Route {
        method: "post",
        path: "/v1/sessions/{id}/fork",
        summary: "A new session from the exact state at a past tick, with changes applied at that tick (as PATCH, PUT .../leader and the obstacle routes); without them it goes on bit for bit as the original did",
        ok: 201,
        errors: &[404, 409, 422, 503],
        example: Some(example_fork),
        query: &[],
    },
    Route {
        method: "post",
        path: "/v1/sessions/{id}/vehicles/{vehicle}/failure",
        summary: "Make a vehicle fail from the next step on (stop, drift, silent), or recover it (null); docs/model.md",
        ok: 200,
        errors: &[404, 409, 422],
        example: Some(example_failure),
        query: &[],
    },
    Route { method: "get", path: "/v1/sessions/{id}/leader", summary: "The virtual leader now", ok: 200, errors: &[404], example: None, query: &[] },
    Route {
        method: "put",
        path: "/v1/sessions/{id}/leader",
        summary: "Hold, go to, follow a path, or teleoperate by velocity",
        ok: 200,
        errors: &[404, 409, 422, 503],
        example: Some(example_leader),
        query: &[],
    },
    Route { method: "get", path: "/v1/sessions/{id}/obstacles", summary: "List the obstacles", ok: 200, errors: &[404, 409, 503], example: None, query: &[] },
    Route {
        method: "post",
        path: "/v1/sessions/{id}/obstacles",
        summary: "Add an obstacle (the next free id when none is given)",
        ok: 201,
        errors: &[404, 409, 422, 503],
        example: Some(example_obstacle),
        query: &[],
    },
    Route { method: "get", path: "/v1/sessions/{id}/obstacles/{obstacle_id}", summary: "One obstacle", ok: 200, errors: &[404, 409, 503], example: None, query: &[] },
    Route {
        method: "put",
        path: "/v1/sessions/{id}/obstacles/{obstacle_id}",
        summary: "Replace an obstacle's shape",
        ok: 200,
        errors: &[404, 409, 422, 503],
        example: Some(example_obstacle),
        query: &[],
    },
    Route { method: "delete", path: "/v1/sessions/{id}/obstacles/{obstacle_id}", summary: "Remove an obstacle", ok: 200, errors: &[404, 409, 503], example: None, query: &[] },
    Route {
        method: "post",
        path: "/v1/sessions/{id}/obstacles/{obstacle_id}/move",
        summary: "Move an obstacle by a displacement",
        ok: 200,
        errors: &[404, 409, 422, 503],
        example: Some(example_move),
        query: &[],
    },
    Route {
        method: "post",
        path: "/v1/sessions/{id}/fault",
        summary: "Make the session's task panic (only with --fault-injection); the server and other sessions run on",
        ok: 202,
        errors: &[403, 404],
        example: None,
        query: &[],
    },
    Route {
        method: "post",
        path: "/v1/experiments",
        summary: "Start an experiment: a base scenario over a grid of settings and seeds, every run stepped in batch. See docs/experiments.md",
        ok: 201,
        errors: &[422, 503],
        example: Some(example_experiment),
        query: &[],
    },
    Route { method: "get", path: "/v1/experiments", summary: "List the experiments: status, runs done, rate", ok: 200, errors: &[], example: None, query: &[] },
    Route { method: "get", path: "/v1/experiments/{id}", summary: "An experiment: status, runs done of total, vehicle-steps per second, ETA", ok: 200, errors: &[404], example: None, query: &[] },
    Route {
        method: "delete",
        path: "/v1/experiments/{id}",
        summary: "Cancel a running experiment (202, kept with its rows so far) or remove one that ended (204)",
        ok: 204,
        errors: &[404],
        example: None,
        query: &[],
    },
    Route {
        method: "get",
        path: "/v1/experiments/{id}/results",
        summary: "The runs done, a row each, and each metric's spread across every grid point's seeds",
        ok: 200,
        errors: &[404, 422],
        example: None,
        query: &[("format", "string", "`json` (default), or `csv`: the runs as text/csv, a row each")],
    },
    Route {
        method: "get",
        path: "/v1/experiments/{id}/ws",
        summary: "WebSocket: the experiment's progress, {\"type\": \"progress\", \"experiment\": …} as runs are done (at most four a second), \
                  then {\"type\": \"done\", …} and a normal close",
        ok: 101,
        errors: &[404, 426],
        example: None,
        query: &[],
    },
    Route { method: "get", path: "/v1/experiments/{id}/runs/{run}", summary: "A run: its values, seed, complete spec and row", ok: 200, errors: &[404], example: None, query: &[] },
    Route {
        method: "post",
        path: "/v1/experiments/{id}/runs/{run}/session",
        summary: "Open a run as a session, paused at its start: advanced to the run's tick, its metrics are the run's",
        ok: 201,
        errors: &[404, 422, 503],
        example: None,
        query: &[],
    },
    Route { method: "get", path: "/v1/recordings", summary: "List the MCAP recordings: name, session, size, time span, message count, state", ok: 200, errors: &[], example: None, query: &[] },
    Route {
        method: "get",
        path: "/v1/recordings/{name}",
        summary: "Download a recording (streamed; Content-Length; a Range header gives 206 with Content-Range)",
        ok: 200,
        errors: &[404, 416],
        example: None,
        query: &[],
    },
    Route { method: "delete", path: "/v1/recordings/{name}", summary: "Delete a finished recording", ok: 204, errors: &[404, 409], example: None, query: &[] },
    Route {
        method: "get",
        path: "/v1/sessions/{id}/ws",
        summary: "WebSocket: description, state frames, events; takes commands. Messages: api/ws/*.schema.json",
        ok: 101,
        errors: &[404, 409, 422, 426, 503],
        example: None,
        query: &[
            ("frame_rate_hz", "number", "State frames per second (default 25), decimated from the tick rate"),
            ("forces", "boolean", "Include the force breakdown in frames (default false)"),
            ("encoding", "string", "`json` (default): states as JSON text; `binary`: each state one binary message, laid out in api/ws/state-frame-binary.md"),
        ],
    },
    Route {
        method: "get",
        path: "/v1/sessions/{id}/foxglove",
        summary: "WebSocket, Foxglove WebSocket protocol v1 (subprotocol foxglove.websocket.v1 or foxglove.sdk.v1): \
                  the recording's channels live, client publishing (Teleop, 3D goal pose and point), parameters. See docs/foxglove.md",
        ok: 101,
        errors: &[400, 404, 409, 422, 426, 503],
        example: None,
        query: &[("frame_rate_hz", "number", "States per second (default 25), decimated from the tick rate")],
    },
];
