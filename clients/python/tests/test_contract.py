"""The client against the contracts in api/: its models have the schemas'
fields (required ones without defaults), and every message and body it
sends validates against the schema of its route or message. A field added
to, renamed in or dropped from the server fails here."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Dict, List, Tuple

import httpx
import jsonschema
import pytest
from referencing import Registry, Resource
from referencing.jsonschema import DRAFT202012

from formation_client import Client, models
from formation_client.stream import _Commands

API = Path(__file__).resolve().parents[3] / "api"
OPENAPI = json.loads((API / "openapi.json").read_text())
SERVER_WS = json.loads((API / "ws" / "server-message.schema.json").read_text())
CLIENT_WS = json.loads((API / "ws" / "client-message.schema.json").read_text())
# The OpenAPI document as one resource, so that its `#/components/...` refs resolve.
REGISTRY = Registry().with_resource("urn:openapi", Resource.from_contents(OPENAPI, default_specification=DRAFT202012))


def at(*keys: str) -> jsonschema.Draft202012Validator:
    """A validator for the schema at ``keys`` inside api/openapi.json."""
    pointer = "/".join(k.replace("~", "~0").replace("/", "~1") for k in keys)
    return jsonschema.Draft202012Validator({"$ref": f"urn:openapi#/{pointer}"}, registry=REGISTRY)


def schema_of(name: str) -> Dict[str, Any]:
    s = OPENAPI["components"]["schemas"].get(name) or SERVER_WS["$defs"].get(name)
    assert s is not None, f"{name} is in neither api/openapi.json nor api/ws/"
    return s


@pytest.mark.parametrize("model", list(models.SCHEMAS), ids=lambda m: m.__name__)
def test_each_model_has_its_schemas_fields(model: type) -> None:
    schema = schema_of(models.SCHEMAS[model])
    ours = {f.name for f in dataclasses.fields(model)} - models.CLIENT_ONLY.get(model, set())
    theirs = set(schema["properties"])
    assert ours == theirs, f"{model.__name__} vs {models.SCHEMAS[model]}: only ours {sorted(ours - theirs)}, only the schema's {sorted(theirs - ours)}"
    without_default = {f.name for f in dataclasses.fields(model) if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
    assert without_default == set(schema.get("required", [])), f"{model.__name__}: required {sorted(schema.get('required', []))}, ours without a default {sorted(without_default)}"


class Recorder(_Commands):
    def __init__(self) -> None:
        self.sent: List[Dict[str, Any]] = []

    def _command(self, message: Dict[str, Any]) -> None:
        self.sent.append({**message, "request_id": len(self.sent) + 1})


def test_every_websocket_command_is_a_client_message() -> None:
    r = Recorder()
    r.hold()
    r.go_to(1, 2)
    r.go_to(1, 2, speed=0.5)
    r.follow_path([(0, 0), (1, 1)], speed=1, looping=True)
    r.velocity(0.1, 0.2)
    r.add_obstacle({"type": "circle", "center": {"x": 0, "y": 0}, "radius": 1})
    r.move_obstacle(3, 1, 1)
    r.replace_obstacle(3, {"type": "rectangle", "center": {"x": 0, "y": 0}, "half_extents": {"x": 1, "y": 2}, "angle": 0})
    r.remove_obstacle(3)
    r.pause()
    r.resume()
    r.update(gains={"k_vl": 0.02}, rate_hz=20)
    validator = jsonschema.Draft202012Validator(CLIENT_WS)
    for m in r.sent:
        errors = [e.message for e in validator.iter_errors(m)]
        assert not errors, (m, errors)
    assert {m["type"] for m in r.sent} == {"set_leader", "add_obstacle", "move_obstacle", "replace_obstacle", "remove_obstacle", "pause", "resume", "update"}


def _route(path: str) -> str:
    parts = path.strip("/").split("/")
    for t in OPENAPI["paths"]:
        ts = t.strip("/").split("/")
        if len(ts) == len(parts) and all(a.startswith("{") or a == b for a, b in zip(ts, parts)):
            return t
    raise AssertionError(f"{path} is not a route of api/openapi.json")


def test_every_http_body_and_answer_holds_to_its_route(client: Client, tmp_path) -> None:
    seen: List[Tuple[str, str, Any, int, Any]] = []

    def record(response: httpx.Response) -> None:
        response.read()
        req = response.request
        body = json.loads(req.content) if req.content else None
        answer = response.json() if response.headers.get("content-type", "").startswith("application/json") else None
        seen.append((req.method, req.url.path, body, response.status_code, answer))

    client.http.event_hooks["response"].append(record)
    client.health(), client.auth(), client.presets(), client.preset("paper-fig6-diamond"), client.sessions()
    s = client.create("paper-fig6-diamond", seed=3, rate_hz=20, real_time_factor=2, paused=True, record=False, name="contract")
    s.info(), s.state(), s.update(rate_hz=10), s.set_gains(k_vl=0.02, rotation=True), s.advance(steps=2), s.advance(until=1.0)
    s.hold(), s.go_to(1, 2, speed=0.5), s.follow_path([(0, 0), (3, 3)], speed=1, looping=False), s.velocity(0.1, 0), s.leader()
    c = s.add_circle(1, 1, 1)
    s.add_rectangle(0, 5, 1, 1, angle=0.5), s.add_polygon([(0, 0), (1, 0), (0, 1)]), s.obstacles()
    s.move_obstacle(c["id"], 1, 0), s.replace_obstacle(c["id"], {"type": "circle", "center": {"x": 0, "y": 0}, "radius": 2}), s.remove_obstacle(c["id"])
    s.resume(), s.pause(), client.recordings()
    s.delete()
    e = client.experiment("paper-fig6-diamond", vary={"params.gains.k_vl": [0.01, 0.02]}, seeds=2, until=2)
    e.session(1).delete(), client.experiments()
    methods = set()
    for method, path, body, status, answer in seen:
        route = _route(path)
        op = OPENAPI["paths"][route][method.lower()]
        methods.add((method, route))
        if body is not None:
            errors = [e.message for e in at("paths", route, method.lower(), "requestBody", "content", "application/json", "schema").iter_errors(body)]
            assert not errors, (method, route, body, errors)
        response = op["responses"].get(str(status))
        assert response is not None, f"{method} {route} answered {status}, which api/openapi.json does not list"
        if answer is not None and "application/json" in response.get("content", {}):
            errors = [e.message for e in at("paths", route, method.lower(), "responses", str(status), "content", "application/json", "schema").iter_errors(answer)]
            assert not errors, (method, route, status, errors)
    assert len(methods) >= 19, methods

