//! The API contracts, generated from the wire types: an OpenAPI 3.1
//! document for HTTP and a JSON Schema for each direction of the WebSocket.
//! `api/` holds the checked-in copies; a test fails when they drift.

use schemars::generate::SchemaSettings;
use schemars::{JsonSchema, SchemaGenerator};
use serde_json::{json, Map, Value};

use super::error::ErrorBody;
use crate::config::{Limits, MIN_REAL_TIME_FACTOR};
use crate::wire::{
    AdvanceRequest, AdvanceResult, ClientMessage, CommandResult, Health, LeaderModeWire, LeaderOut, MoveObstacle,
    ObstacleWire, PresetDetail, PresetSummary, ServerMessage, SessionInfo, SessionPatch, SessionSpec, StateFrame,
};
use formation_core::params::MAX_MAGNITUDE;
use formation_core::MAX_OBSTACLE_ID;

mod routes;

pub use routes::{Route, ROUTES};

fn generator() -> SchemaGenerator {
    SchemaSettings::draft2020_12()
        .with(|s| {
            s.definitions_path = "/components/schemas/".into();
        })
        .into_generator()
}

fn schema<T: JsonSchema + ?Sized>(g: &mut SchemaGenerator) -> Value {
    g.subschema_for::<T>().to_value()
}

/// The request body schema of an operation.
fn request_schema(g: &mut SchemaGenerator, method: &str, path: &str) -> Option<Value> {
    Some(match (method, path) {
        ("post", "/v1/sessions") => schema::<SessionSpec>(g),
        ("patch", "/v1/sessions/{id}") => schema::<SessionPatch>(g),
        ("post", "/v1/sessions/{id}/advance") => schema::<AdvanceRequest>(g),
        ("put", "/v1/sessions/{id}/leader") => schema::<LeaderModeWire>(g),
        ("post", "/v1/sessions/{id}/obstacles") | ("put", "/v1/sessions/{id}/obstacles/{obstacle_id}") => {
            schema::<ObstacleWire>(g)
        }
        ("post", "/v1/sessions/{id}/obstacles/{obstacle_id}/move") => schema::<MoveObstacle>(g),
        ("post", "/v1/sessions/{id}/seek") => schema::<crate::wire::SeekRequest>(g),
        ("post", "/v1/sessions/{id}/vehicles/{vehicle}/failure") => schema::<crate::wire::FailureRequest>(g),
        ("post", "/v1/sessions/{id}/fork") => schema::<crate::wire::ForkRequest>(g),
        ("post", "/v1/experiments") => schema::<crate::wire::ExperimentRequest>(g),
        ("post", "/v1/experiments/{id}/runs/{run}/session") => schema::<crate::wire::RunSessionRequest>(g),
        _ => return None,
    })
}

/// The success body schema of an operation.
fn response_schema(g: &mut SchemaGenerator, method: &str, path: &str) -> Option<Value> {
    let applied_with_obstacle = |g: &mut SchemaGenerator| {
        json!({
            "type": "object",
            "required": ["tick", "command_seq", "obstacle"],
            "properties": {
                "tick": { "type": "integer", "minimum": 0, "description": "The first tick whose state reflects the command." },
                "command_seq": { "type": "integer", "minimum": 0 },
                "obstacle": schema::<ObstacleWire>(g),
            }
        })
    };
    Some(match (method, path) {
        ("get", "/healthz") => schema::<Health>(g),
        ("get", "/metrics") => return None,
        ("get", "/v1/presets") => schema::<Vec<PresetSummary>>(g),
        ("get", "/v1/auth") => schema::<crate::wire::AuthInfo>(g),
        ("get", "/v1/cluster") => schema::<crate::wire::ClusterInfo>(g),
        ("get", "/v1/presets/{name}") => schema::<PresetDetail>(g),
        ("get", "/v1/recordings") => schema::<Vec<crate::wire::RecordingInfo>>(g),
        ("get", "/v1/sessions") => schema::<Vec<SessionInfo>>(g),
        ("get", "/v1/experiments") => schema::<Vec<crate::wire::ExperimentInfo>>(g),
        ("post", "/v1/experiments") | ("get", "/v1/experiments/{id}") => schema::<crate::wire::ExperimentInfo>(g),
        ("get", "/v1/experiments/{id}/results") => schema::<crate::wire::ExperimentResults>(g),
        ("get", "/v1/experiments/{id}/runs/{run}") => schema::<crate::wire::RunDetail>(g),
        ("post", "/v1/experiments/{id}/runs/{run}/session") => schema::<SessionInfo>(g),
        ("post", "/v1/sessions") | ("get" | "patch", "/v1/sessions/{id}") | ("post", "/v1/sessions/{id}/fork") => {
            schema::<SessionInfo>(g)
        }
        ("get", "/v1/sessions/{id}/history") => schema::<crate::wire::HistoryWire>(g),
        ("post", "/v1/sessions/{id}/seek") => schema::<crate::wire::SeekResult>(g),
        ("post", "/v1/sessions/{id}/advance") => schema::<AdvanceResult>(g),
        ("get", "/v1/sessions/{id}/state") => schema::<StateFrame>(g),
        ("get", "/v1/sessions/{id}/leader") => schema::<LeaderOut>(g),
        ("get", "/v1/sessions/{id}/obstacles") => schema::<Vec<ObstacleWire>>(g),
        ("get", "/v1/sessions/{id}/obstacles/{obstacle_id}") => schema::<ObstacleWire>(g),
        ("post", "/v1/sessions/{id}/obstacles")
        | ("put", "/v1/sessions/{id}/obstacles/{obstacle_id}")
        | ("post", "/v1/sessions/{id}/obstacles/{obstacle_id}/move") => applied_with_obstacle(g),
        ("put", "/v1/sessions/{id}/leader")
        | ("delete", "/v1/sessions/{id}/obstacles/{obstacle_id}")
        | ("post", "/v1/sessions/{id}/vehicles/{vehicle}/failure") => schema::<CommandResult>(g),
        _ => return None,
    })
}

fn status_text(code: u16) -> &'static str {
    match code {
        101 => "Switching to the WebSocket protocol",
        200 => "OK",
        201 => "Created",
        202 => "Accepted",
        204 => "No content",
        400 => "Malformed JSON, unknown field or bad path parameter",
        403 => "Forbidden by the server's configuration",
        404 => "No such session, obstacle, preset, recording or route",
        409 => "The session is not in a state that allows this (failed, ended, not paused) or the obstacle id is taken",
        413 => "Body larger than max_body_bytes",
        415 => "Body not sent as application/json",
        416 => "The Range cannot be satisfied",
        422 => "A value breaks a rule or a limit; `field` names it",
        426 => "Not a WebSocket upgrade request",
        429 => "Too many commands from this client",
        503 => "Too many sessions or clients, the session is busy, or the server is shutting down",
        _ => "Internal error",
    }
}

/// The OpenAPI 3.1 document of the HTTP API, for the default limits (the
/// checked-in `api/openapi.json`).
pub fn openapi() -> Value {
    openapi_for(&Limits::default())
}

/// The schema of a path parameter.
fn path_parameter(name: &str) -> Value {
    match name {
        "id" => json!({ "type": "integer", "minimum": 0, "maximum": u64::MAX }),
        "obstacle_id" => json!({ "type": "integer", "minimum": 0, "maximum": MAX_OBSTACLE_ID }),
        "run" => json!({ "type": "integer", "minimum": 0, "maximum": u64::MAX }),
        "vehicle" => json!({ "type": "integer", "minimum": 0, "maximum": u32::MAX }),
        _ => json!({ "type": "string", "minLength": 1 }),
    }
}

/// The schema of a query parameter.
fn query_parameter(name: &str, ty: &str, l: &Limits) -> Value {
    match name {
        "seed" | "tick" => json!({ "type": "integer", "minimum": 0, "maximum": u64::MAX }),
        "frame_rate_hz" => json!({ "type": "number", "exclusiveMinimum": 0, "maximum": l.max_frame_rate_hz }),
        "encoding" => json!({ "type": "string", "enum": ["json", "binary"] }),
        "format" => json!({ "type": "string", "enum": ["json", "csv"] }),
        _ => json!({ "type": ty }),
    }
}

/// The ranges the server checks, written into the schemas so that a
/// request that fits the document is not refused for a number or a count
/// (what the schema cannot say, a polygon that crosses itself or a leader
/// speed over the session's own limit, is a 422).
fn constrain(schemas: &mut Value, l: &Limits) {
    bound_integers(schemas);
    let mut set = |schema: &str, field: &str, extra: Value| {
        let target = &mut schemas[schema]["properties"][field];
        assert!(target.is_object(), "{schema}.{field} is in the document");
        for (k, v) in extra.as_object().expect("constraints are objects") {
            target[k] = v.clone();
        }
    };
    let non_negative = json!({ "minimum": 0, "maximum": MAX_MAGNITUDE });
    let positive = json!({ "exclusiveMinimum": 0, "maximum": MAX_MAGNITUDE });
    for f in ["k_vl", "k_iv", "k_ob", "k_f", "k_vv"] {
        set("GainsPatch", f, non_negative.clone());
    }
    set(
        "GainsPatch",
        "vehicle_range",
        json!({ "exclusiveMinimum": 0, "maximum": formation_core::params::MAX_VEHICLE_RANGE }),
    );
    for f in ["clip", "sensing_range"] {
        set("GainsPatch", f, positive.clone());
    }
    for f in ["max_speed", "max_accel", "teleop_timeout", "max_turn_rate"] {
        set("LeaderLimitsPatch", f, positive.clone());
    }
    set("VehiclePatch", "handle_distance", json!({ "minimum": 1e-6, "maximum": MAX_MAGNITUDE }));
    for f in ["mass", "inertia"] {
        set("VehiclePatch", f, positive.clone());
    }
    set("VehiclePatch", "body_radius", non_negative.clone());
    for f in ["runaway_speed", "runaway_distance"] {
        set("ParamsPatch", f, positive.clone());
    }
    for s in ["SessionSpec", "SessionPatch"] {
        set(s, "rate_hz", json!({ "minimum": l.min_rate_hz, "maximum": l.max_rate_hz }));
        set(s, "real_time_factor", json!({ "minimum": MIN_REAL_TIME_FACTOR, "maximum": l.max_real_time_factor }));
        set(s, "name", json!({ "maxLength": 200, "pattern": "^[^\\u0000-\\u001f\\u007f-\\u009f]*$" }));
    }
    set("SessionSpec", "seed", json!({ "maximum": u64::MAX }));
    set("SessionSpec", "vehicles", json!({ "maxItems": l.max_vehicles }));
    set("SessionSpec", "obstacles", json!({ "maxItems": l.max_obstacles }));
    set("AdvanceRequest", "steps", json!({ "minimum": 1, "maximum": l.max_advance_steps }));
    set("AdvanceRequest", "sample_every", json!({ "minimum": 1, "maximum": l.max_advance_steps }));
    // Exactly one of the two (a null one is not given).
    schemas["AdvanceRequest"]["oneOf"] = json!([
        { "required": ["steps"], "properties": { "steps": { "type": "integer" } } },
        { "required": ["until"], "properties": { "until": { "type": "number" } } },
    ]);
    let Some(shapes) = schemas["ObstacleWire"]["oneOf"].as_array_mut() else {
        panic!("ObstacleWire is a tagged union")
    };
    for shape in shapes {
        let p = &mut shape["properties"];
        p["id"]["maximum"] = json!(MAX_OBSTACLE_ID);
        match p["type"]["const"].as_str() {
            Some("circle") => p["radius"]["exclusiveMinimum"] = json!(0),
            Some("polygon") => {
                p["vertices"]["minItems"] = json!(3);
                p["vertices"]["maxItems"] = json!(l.max_vertices);
            }
            Some("polyline") => {
                p["vertices"]["minItems"] = json!(2);
                p["vertices"]["maxItems"] = json!(l.max_vertices);
            }
            _ => {}
        }
    }
}

/// Every integer gets the largest value of its format (schemars gives only
/// the smallest), so that a number that fits the document fits the field.
fn bound_integers(v: &mut Value) {
    match v {
        Value::Object(o) => {
            let max = match o.get("format").and_then(Value::as_str) {
                Some("uint8") => Some(json!(u8::MAX)),
                Some("uint16") => Some(json!(u16::MAX)),
                Some("uint32") => Some(json!(u32::MAX)),
                Some("uint64" | "uint") => Some(json!(u64::MAX)),
                Some("int32") => Some(json!(i32::MAX)),
                Some("int64" | "int") => Some(json!(i64::MAX)),
                _ => None,
            };
            if let Some(max) = max {
                o.entry("maximum").or_insert(max);
            }
            o.values_mut().for_each(bound_integers);
        }
        Value::Array(a) => a.iter_mut().for_each(bound_integers),
        _ => {}
    }
}

/// The document for a server's limits (served at `/openapi.json`).
pub fn openapi_for(limits: &Limits) -> Value {
    let mut g = generator();
    let error = schema::<ErrorBody>(&mut g);
    let mut paths = Map::new();
    for r in ROUTES {
        let mut parameters = Vec::new();
        let id = if r.path.starts_with("/v1/experiments") { "Experiment id" } else { "Session id" };
        for (name, desc) in [
            ("id", id),
            ("obstacle_id", "Obstacle id"),
            ("vehicle", "Vehicle index, from 0"),
            ("run", "Run number, from 0"),
            ("name", "Preset or recording name"),
        ] {
            if r.path.contains(&format!("{{{name}}}")) {
                let mut ty = path_parameter(name);
                if name == "name" && r.path.starts_with("/v1/recordings") {
                    ty["maxLength"] = json!(200);
                    ty["pattern"] = json!("^[A-Za-z0-9_-]+(\\.[A-Za-z0-9_-]+)*\\.mcap(\\.partial)?$");
                }
                parameters
                    .push(json!({ "name": name, "in": "path", "required": true, "description": desc, "schema": ty }));
            }
        }
        for (name, ty, desc) in r.query {
            parameters.push(json!({ "name": name, "in": "query", "required": false, "description": desc, "schema": query_parameter(name, ty, limits) }));
        }
        let mut responses = Map::new();
        let ok_body = response_schema(&mut g, r.method, r.path);
        let mut ok = json!({ "description": status_text(r.ok) });
        if let Some(s) = ok_body {
            ok["content"] = json!({ "application/json": { "schema": s } });
            if r.path == "/v1/experiments/{id}/results" {
                ok["content"]["text/csv"] = json!({ "schema": { "type": "string" } });
            }
        } else if r.path == "/metrics" {
            ok["content"] = json!({ "text/plain": { "schema": { "type": "string" } } });
        } else if r.path == "/v1/recordings/{name}" && r.method == "get" {
            ok["content"] = json!({ "application/octet-stream": { "schema": { "type": "string", "contentMediaType": "application/octet-stream" } } });
            responses.insert(
                "206".into(),
                json!({ "description": "The requested byte range", "content": { "application/octet-stream": { "schema": { "type": "string" } } } }),
            );
        }
        if r.method == "delete" && r.path == "/v1/experiments/{id}" {
            let info = schema::<crate::wire::ExperimentInfo>(&mut g);
            responses.insert(
                "202".into(),
                json!({ "description": "It was running: cancelled, and kept with its rows so far", "content": { "application/json": { "schema": info } } }),
            );
        }
        responses.insert(r.ok.to_string(), ok);
        let body = request_schema(&mut g, r.method, r.path);
        let mut errors: Vec<u16> = r.errors.to_vec();
        errors.extend([429, 500]);
        if body.is_some() || !parameters.is_empty() {
            errors.push(400);
        }
        if body.is_some() {
            errors.extend([413, 415]);
        }
        errors.sort_unstable();
        errors.dedup();
        for code in errors {
            responses.insert(
                code.to_string(),
                json!({ "description": status_text(code), "content": { "application/json": { "schema": error.clone() } } }),
            );
        }
        let mut op = json!({
            "summary": r.summary,
            "operationId": operation_id(r.method, r.path),
            "responses": responses,
        });
        if !parameters.is_empty() {
            op["parameters"] = Value::Array(parameters);
        }
        if let Some(s) = body {
            let mut content = json!({ "schema": s });
            if let Some(example) = r.example {
                content["example"] = example();
            }
            // Opening a run as a session takes a body or none.
            let required = !r.path.ends_with("/session");
            op["requestBody"] = json!({ "required": required, "content": { "application/json": content } });
        }
        let entry = paths.entry(r.path.to_string()).or_insert_with(|| json!({}));
        entry[r.method] = op;
    }
    let mut schemas = Value::Object(g.take_definitions(true));
    constrain(&mut schemas, limits);
    json!({
        "openapi": "3.1.0",
        "info": {
            "title": "formation-server",
            "version": env!("CARGO_PKG_VERSION"),
            "description": "Decentralized formation control sessions: create, watch, steer. Errors share one body: {code, field, message}. WebSocket messages are described by api/ws/client-message.schema.json and api/ws/server-message.schema.json.",
        },
        "servers": [{ "url": "http://127.0.0.1:8080" }],
        "paths": paths,
        "components": { "schemas": schemas },
    })
}

fn operation_id(method: &str, path: &str) -> String {
    let mut id = method.to_string();
    for part in path.trim_start_matches('/').split('/') {
        let part = part.trim_start_matches('{').trim_end_matches('}');
        id.push('_');
        id.push_str(&part.replace(['-', '.'], "_"));
    }
    id
}

/// The root JSON Schema of one WebSocket direction.
fn root<T: JsonSchema>(title: &str) -> Value {
    let mut v = SchemaSettings::draft2020_12().into_generator().into_root_schema_for::<T>().to_value();
    v["title"] = json!(title);
    v
}

/// `(file name under api/ws/, schema)`: one for each direction (any
/// message), and one for each message type under `server/` and `client/`.
pub fn ws_schemas() -> Vec<(String, Value)> {
    let mut out = Vec::new();
    for (dir, union) in [
        ("server", root::<ServerMessage>("A message the server sends on /v1/sessions/{id}/ws")),
        ("client", root::<ClientMessage>("A message a client sends on /v1/sessions/{id}/ws")),
    ] {
        for variant in union["oneOf"].as_array().expect("tagged enums give oneOf") {
            let kind = variant["properties"]["type"]["const"].as_str().expect("every message has a type");
            let mut one = variant.clone();
            one["$schema"] = union["$schema"].clone();
            one["title"] =
                json!(format!("The `{kind}` message ({dir} to {})", if dir == "server" { "client" } else { "server" }));
            if let Some(defs) = union.get("$defs") {
                one["$defs"] = defs.clone();
            }
            out.push((format!("{dir}/{kind}.schema.json"), one));
        }
        out.push((format!("{dir}-message.schema.json"), union));
    }
    out
}

/// Every contract file under `api/`, as pretty JSON text.
pub fn files() -> Vec<(String, String)> {
    let pretty = |v: &Value| serde_json::to_string_pretty(v).expect("schemas serialise") + "\n";
    let mut out = vec![("openapi.json".to_string(), pretty(&openapi()))];
    for (name, v) in ws_schemas() {
        out.push((format!("ws/{name}"), pretty(&v)));
    }
    out.push(("ws/state-frame-binary.md".to_string(), crate::wire::binary::layout_markdown()));
    out
}
