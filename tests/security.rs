//! Who may do what, over real sockets: tokens and
//! their roles on HTTP, on our WebSocket and on Foxglove's, and a server
//! that will not listen beyond loopback with no tokens.

mod common;

use std::time::Duration;

use common::*;
use formation_server::config::{Auth, Role};
use serde_json::{json, Value};

const VIEWER: &str = "viewer-token-0123456789";
const OPERATOR: &str = "operator-token-0123456789";
const ADMIN: &str = "admin-token-0123456789";

fn secured() -> formation_server::Config {
    let mut cfg = test_config();
    cfg.auth =
        Auth::new(vec![(Role::Viewer, VIEWER.into()), (Role::Operator, OPERATOR.into()), (Role::Admin, ADMIN.into())])
            .unwrap();
    cfg
}

async fn call(
    srv: &TestServer,
    method: &str,
    path: &str,
    token: Option<&str>,
    body: Option<Value>,
) -> (u16, Value, Option<String>) {
    let mut req = srv.http.request(method.parse().unwrap(), srv.url(path));
    if let Some(t) = token {
        req = req.header("authorization", format!("Bearer {t}"));
    }
    if let Some(b) = body {
        req = req.json(&b);
    }
    let r = req.send().await.unwrap();
    let status = r.status().as_u16();
    let challenge = r.headers().get("www-authenticate").map(|v| v.to_str().unwrap().to_string());
    let text = r.text().await.unwrap();
    (status, serde_json::from_str(&text).unwrap_or(Value::Null), challenge)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_route_needs_a_token_of_its_role() {
    let mut srv = TestServer::start(secured()).await;
    // Open: health and the API document.
    assert_eq!(call(&srv, "GET", "/healthz", None, None).await.0, 200);
    assert_eq!(call(&srv, "GET", "/openapi.json", None, None).await.0, 200);
    // No token, a wrong token: 401 with the usual body and a challenge.
    let (s, v, challenge) = call(&srv, "GET", "/v1/sessions", None, None).await;
    assert_eq!((s, v["code"].as_str(), challenge.as_deref()), (401, Some("unauthorized"), Some("Bearer")), "{v}");
    let (s, v, _) = call(&srv, "GET", "/v1/sessions", Some("not-a-token-of-this-server"), None).await;
    assert_eq!((s, v["code"].as_str()), (401, Some("unauthorized")), "{v}");
    // Only an admin creates.
    for t in [VIEWER, OPERATOR] {
        let (s, v, _) = call(&srv, "POST", "/v1/sessions", Some(t), Some(diamond(10.0))).await;
        assert_eq!((s, v["code"].as_str()), (403, Some("forbidden")), "{v}");
    }
    let (s, v, _) = call(&srv, "POST", "/v1/sessions", Some(ADMIN), Some(diamond(10.0))).await;
    assert_eq!(s, 201, "{v}");
    let id = v["id"].as_u64().unwrap();
    // A viewer reads but does not command.
    assert_eq!(call(&srv, "GET", &format!("/v1/sessions/{id}/state"), Some(VIEWER), None).await.0, 200);
    assert_eq!(call(&srv, "GET", "/metrics", Some(VIEWER), None).await.0, 200);
    let hold = json!({ "mode": "go_to", "target": { "x": 5, "y": 5 } });
    let (s, v, _) = call(&srv, "PUT", &format!("/v1/sessions/{id}/leader"), Some(VIEWER), Some(hold.clone())).await;
    assert_eq!((s, v["code"].as_str()), (403, Some("forbidden")), "{v}");
    assert!(v["message"].as_str().unwrap().contains("operator"), "{v}");
    // The past: a viewer reads it; seeking and forking are an operator's.
    assert_eq!(call(&srv, "GET", &format!("/v1/sessions/{id}/history"), Some(VIEWER), None).await.0, 200);
    assert_eq!(call(&srv, "GET", &format!("/v1/sessions/{id}/state?tick=0"), Some(VIEWER), None).await.0, 200);
    for route in ["seek", "fork"] {
        let path = format!("/v1/sessions/{id}/{route}");
        let (s, v, _) = call(&srv, "POST", &path, Some(VIEWER), Some(json!({ "tick": 0 }))).await;
        assert_eq!((s, v["code"].as_str()), (403, Some("forbidden")), "{route}: {v}");
    }
    let (s, v, _) =
        call(&srv, "POST", &format!("/v1/sessions/{id}/fork"), Some(OPERATOR), Some(json!({ "tick": 0 }))).await;
    assert_eq!(s, 201, "{v}");
    let fork = v["id"].as_u64().unwrap();
    assert_eq!(call(&srv, "DELETE", &format!("/v1/sessions/{fork}"), Some(ADMIN), None).await.0, 204);
    let (s, v, _) =
        call(&srv, "POST", &format!("/v1/sessions/{id}/seek"), Some(OPERATOR), Some(json!({ "tick": 0 }))).await;
    assert_eq!(s, 200, "{v}");
    // An operator commands, but does not delete.
    assert_eq!(call(&srv, "PUT", &format!("/v1/sessions/{id}/leader"), Some(OPERATOR), Some(hold)).await.0, 200);
    assert_eq!(
        call(&srv, "PATCH", &format!("/v1/sessions/{id}"), Some(OPERATOR), Some(json!({ "paused": false }))).await.0,
        200
    );
    assert_eq!(call(&srv, "DELETE", &format!("/v1/sessions/{id}"), Some(OPERATOR), None).await.0, 403);
    // A token in the query works where headers cannot be set, and is not
    // taken for a query parameter of the route.
    let r = srv.http.get(srv.url(&format!("/v1/sessions/{id}?access_token={VIEWER}"))).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    // The admin deletes.
    assert_eq!(call(&srv, "DELETE", &format!("/v1/sessions/{id}"), Some(ADMIN), None).await.0, 204);
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_commands_need_the_operator_role() {
    let mut srv = TestServer::start(secured()).await;
    let (_, v, _) = call(&srv, "POST", "/v1/sessions", Some(ADMIN), Some(diamond(10.0))).await;
    let id = v["id"].as_u64().unwrap();
    // No token: refused at the handshake.
    match tokio_tungstenite::connect_async(srv.ws_url(&format!("/v1/sessions/{id}/ws"))).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => assert_eq!(r.status().as_u16(), 401),
        other => panic!("let in without a token: {:?}", other.map(|_| ())),
    }
    // A viewer watches, and its commands are refused with the usual body.
    let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws?frame_rate_hz=5&access_token={VIEWER}")).await;
    assert_eq!(ws.next_json(Duration::from_secs(5)).await.unwrap()["type"], "description");
    assert!(ws.next_of("state", Duration::from_secs(5)).await.is_some());
    ws.send(json!({ "type": "set_leader", "request_id": 1, "leader": { "mode": "hold" } })).await;
    let r = ws.reply_to(&json!(1), Duration::from_secs(5)).await;
    assert_eq!((r["type"].as_str(), r["code"].as_str()), (Some("error"), Some("forbidden")), "{r}");
    ws.send(json!({ "type": "subscribe", "request_id": 2, "frame_rate_hz": 2 })).await;
    assert_eq!(ws.reply_to(&json!(2), Duration::from_secs(5)).await["type"], "ack");
    // An operator's are acked.
    let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws?access_token={OPERATOR}")).await;
    ws.send(json!({ "type": "set_leader", "request_id": 3, "leader": { "mode": "hold" } })).await;
    assert_eq!(ws.reply_to(&json!(3), Duration::from_secs(5)).await["type"], "ack");

    // Foxglove's: a viewer's twist is a status error and moves nothing.
    let mut fox = srv.foxglove(&format!("/v1/sessions/{id}/foxglove?access_token={VIEWER}")).await.unwrap();
    assert_eq!(fox.next_json(Duration::from_secs(5)).await.unwrap()["op"], "serverInfo");
    let adv = json!({ "op": "advertise", "channels": [{ "id": 1, "topic": "/cmd_vel", "encoding": "json", "schemaName": "geometry_msgs/Twist" }] });
    fox.send(adv).await;
    let twist = br#"{"linear":{"x":1,"y":0,"z":0},"angular":{"x":0,"y":0,"z":0}}"#;
    let mut data = vec![1u8, 1, 0, 0, 0];
    data.extend_from_slice(twist);
    use futures_util::SinkExt;
    fox.stream.send(tokio_tungstenite::tungstenite::Message::Binary(data.into())).await.unwrap();
    let mut refused = None;
    for _ in 0..20 {
        match fox.next_json(Duration::from_secs(2)).await {
            Some(m) if m["op"] == "status" => {
                refused = Some(m);
                break;
            }
            Some(_) => continue,
            None => break,
        }
    }
    let refused = refused.expect("a status for the refused twist");
    assert_eq!(refused["level"], 2);
    assert!(refused["message"].as_str().unwrap().contains("operator"), "{refused}");
    let leader = call(&srv, "GET", &format!("/v1/sessions/{id}/leader"), Some(VIEWER), None).await.1;
    assert_eq!(leader["mode"]["mode"], "hold", "{leader}");
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_tokens_means_loopback_only_unless_told_otherwise() {
    // Any address but loopback with no tokens: refused, saying why.
    let listener = tokio::net::TcpListener::bind("0.0.0.0:0").await.unwrap();
    let mut cfg = test_config();
    let err = formation_server::start(listener, cfg.clone()).await.err().expect("refused");
    assert!(err.to_string().contains("no API tokens") && err.to_string().contains("--insecure-no-auth"), "{err}");
    // Told, it serves.
    cfg.auth.insecure_no_auth = true;
    let listener = tokio::net::TcpListener::bind("0.0.0.0:0").await.unwrap();
    assert!(formation_server::start(listener, cfg).await.is_ok());
    // With tokens, it serves too.
    let listener = tokio::net::TcpListener::bind("0.0.0.0:0").await.unwrap();
    assert!(formation_server::start(listener, secured()).await.is_ok());
}

/// A foreign page cannot drive a
/// session over a WebSocket or a command, and a re-pointed name (DNS
/// rebinding) is refused; clients that send no Origin are not affected.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foreign_pages_and_foreign_host_names_are_refused() {
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let mut cfg = test_config();
    cfg.allowed_hosts = vec!["formation.example".into()];
    let mut srv = TestServer::start(cfg).await;
    let id = srv.create(diamond(10.0)).await;
    let upgrade = |path: String, headers: Vec<(&'static str, String)>| {
        let mut req = srv.ws_url(&path).into_client_request().unwrap();
        for (k, v) in headers {
            req.headers_mut().insert(k, v.parse().unwrap());
        }
        tokio_tungstenite::connect_async(req)
    };
    let status = |r: Result<_, tokio_tungstenite::tungstenite::Error>| match r {
        Ok(_) => 101,
        Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => resp.status().as_u16(),
        Err(e) => panic!("{e}"),
    };
    let ws = format!("/v1/sessions/{id}/ws");
    assert_eq!(status(upgrade(ws.clone(), vec![("origin", "http://evil.example".into())]).await.map(|_| ())), 403);
    assert_eq!(status(upgrade(ws.clone(), vec![("origin", "http://localhost:5173".into())]).await.map(|_| ())), 101);
    assert_eq!(status(upgrade(ws.clone(), vec![]).await.map(|_| ())), 101, "no Origin: not a browser");
    let fox = format!("/v1/sessions/{id}/foxglove");
    let proto = ("sec-websocket-protocol", "foxglove.websocket.v1".to_string());
    assert_eq!(
        status(upgrade(fox.clone(), vec![proto.clone(), ("origin", "https://evil.example".into())]).await.map(|_| ())),
        403
    );
    assert_eq!(status(upgrade(fox, vec![proto, ("origin", "https://app.foxglove.dev".into())]).await.map(|_| ())), 101);
    // A command from a foreign page: refused, with the usual body.
    let r = srv
        .http
        .put(srv.url(&format!("/v1/sessions/{id}/leader")))
        .header("origin", "http://evil.example")
        .json(&json!({ "mode": "hold" }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 403);
    let v: Value = r.json().await.unwrap();
    assert_eq!((v["code"].as_str(), v["field"].as_str()), (Some("forbidden_origin"), Some("Origin")), "{v}");
    // Host names: loopback and the allowed ones are served, others refused.
    for (host, want) in
        [("evil.example", 403), ("evil.example:8080", 403), ("localhost:8080", 200), ("formation.example:8080", 200)]
    {
        let r = srv.http.get(srv.url("/v1/sessions")).header("host", host).send().await.unwrap();
        assert_eq!(r.status().as_u16(), want, "Host: {host}");
        if want == 403 {
            let v: Value = r.json().await.unwrap();
            assert_eq!(v["code"], "forbidden_host", "{v}");
        }
    }
    srv.stop().await;
}

/// A second server on the same recordings
/// folder refuses to start (and so leaves the first one's live recordings
/// alone), and links in the folder are not served or listed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_server_per_recordings_folder_and_no_links_followed() {
    let cfg = test_config();
    let dir = cfg.recorder.as_ref().unwrap().dir.clone();
    let mut first = TestServer::start(cfg.clone()).await;
    let id = first.create(diamond(10.0)).await;
    let info = first.get(&format!("/v1/sessions/{id}")).await;
    let live = format!("{}.partial", info["recording"]["file"].as_str().unwrap());
    common::eventually("the first server records", Duration::from_secs(5), || {
        std::future::ready(dir.join(&live).is_file().then_some(()))
    })
    .await;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let err = formation_server::start(listener, cfg).await.err().expect("a second server on the folder is refused");
    assert!(err.to_string().contains("is using the recordings folder"), "{err}");
    assert!(err.to_string().contains(&std::process::id().to_string()), "names the server that has it: {err}");
    assert!(dir.join(&live).is_file(), "the first server's live recording is untouched");

    // A link dressed as a recording, to a file outside the folder.
    let outside = temp_dir("outside").join("secret.mcap");
    std::fs::write(&outside, b"not yours").unwrap();
    std::os::unix::fs::symlink(&outside, dir.join("session-99-1.mcap")).unwrap();
    let (s, v) = first.call("GET", "/v1/recordings/session-99-1.mcap", None).await;
    assert_eq!((s, v["code"].as_str()), (404, Some("recording_not_found")), "{v}");
    let list = first.get("/v1/recordings").await;
    assert!(!list.to_string().contains("session-99-1"), "{list}");
    first.stop().await;
}

/// A WebSocket handshake on a raw socket, so that a test can send what no
/// client library would; the socket after the server's 101.
async fn raw_upgrade(srv: &TestServer, path: &str) -> tokio::net::TcpStream {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut tcp = tokio::net::TcpStream::connect(srv.addr).await.unwrap();
    let req = format!(
        "GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
         Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    );
    tcp.write_all(req.as_bytes()).await.unwrap();
    let mut head = Vec::new();
    let mut b = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        tcp.read_exact(&mut b).await.unwrap();
        head.push(b[0]);
    }
    assert!(head.starts_with(b"HTTP/1.1 101"), "{}", String::from_utf8_lossy(&head));
    tcp
}

/// A client frame (masked with a zero key) of `first` (FIN, RSV, opcode).
fn frame(first: u8, payload: &[u8]) -> Vec<u8> {
    assert!(payload.len() < 126);
    let mut f = vec![first, 0x80 | payload.len() as u8, 0, 0, 0, 0];
    f.extend_from_slice(payload);
    f
}

/// The code of the close frame the server sends, skipping its other frames.
async fn close_code(tcp: &mut tokio::net::TcpStream) -> Option<u16> {
    use tokio::io::AsyncReadExt;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
    loop {
        let mut h = [0u8; 2];
        tokio::time::timeout_at(deadline, tcp.read_exact(&mut h)).await.ok()?.ok()?;
        let mut len = (h[1] & 0x7f) as usize;
        if len == 126 {
            let mut l = [0u8; 2];
            tcp.read_exact(&mut l).await.ok()?;
            len = u16::from_be_bytes(l) as usize;
        } else if len == 127 {
            let mut l = [0u8; 8];
            tcp.read_exact(&mut l).await.ok()?;
            len = u64::from_be_bytes(l) as usize;
        }
        let mut body = vec![0u8; len];
        tcp.read_exact(&mut body).await.ok()?;
        if h[0] & 0x0f == 0x8 {
            return (body.len() >= 2).then(|| u16::from_be_bytes([body[0], body[1]]));
        }
    }
}

/// Protocol violations close with RFC 6455's codes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn protocol_violations_close_with_their_codes() {
    use tokio::io::AsyncWriteExt;
    let mut srv = TestServer::start(test_config()).await;
    let id = srv.create(diamond(1.0)).await;
    let ws = format!("/v1/sessions/{id}/ws?frame_rate_hz=1");
    // Text that is not UTF-8: 1007.
    let mut tcp = raw_upgrade(&srv, &ws).await;
    tcp.write_all(&frame(0x81, &[0xff, 0xfe, 0xfd])).await.unwrap();
    assert_eq!(close_code(&mut tcp).await, Some(1007));
    // Reserved bits set: 1002.
    let mut tcp = raw_upgrade(&srv, &ws).await;
    tcp.write_all(&frame(0xC1, b"{}")).await.unwrap();
    assert_eq!(close_code(&mut tcp).await, Some(1002));
    // An unknown opcode: 1002.
    let mut tcp = raw_upgrade(&srv, &ws).await;
    tcp.write_all(&frame(0x83, b"x")).await.unwrap();
    assert_eq!(close_code(&mut tcp).await, Some(1002));
    srv.stop().await;
}

/// A client that reads nothing does not hold the
/// shutdown for its stall timeout.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_client_does_not_hold_the_shutdown() {
    let mut cfg = test_config();
    cfg.ws_stall_timeout = Duration::from_secs(120);
    cfg.recorder = None;
    let mut srv = TestServer::start(cfg).await;
    // Big states, so that the writer is stuck on a full socket soon.
    let n = 400;
    let offsets: Vec<Value> = (0..n)
        .map(|i| json!({ "leader_offset": { "x": (i % 20) as f64 * 3.0, "y": (i / 20) as f64 * 3.0 } }))
        .collect();
    let starts: Vec<Value> =
        (0..n).map(|i| json!({ "x": (i % 20) as f64 * 3.0, "y": (i / 20) as f64 * 3.0 })).collect();
    let id = srv.create(json!({ "rate_hz": 50, "formation": { "vehicles": offsets }, "vehicles": starts })).await;
    let _stalled = raw_upgrade(&srv, &format!("/v1/sessions/{id}/ws?frame_rate_hz=50")).await;
    tokio::time::sleep(Duration::from_secs(3)).await;
    let took = srv.stop().await;
    // The promise is 10 s; the stall timeout here is 120 s.
    assert!(took < Duration::from_secs(10), "shutdown took {took:?}");
}

/// A budget over all sessions, and a rate of session
/// creation per client.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_share_a_budget_and_creation_is_rate_limited() {
    let mut cfg = test_config();
    cfg.limits.max_total_vehicles = 10;
    cfg.limits.max_total_obstacles = 2;
    let mut srv = TestServer::start(cfg).await;
    // The diamond has four vehicles: two fit, a third does not.
    let a = srv.create(diamond(10.0)).await;
    let _b = srv.create(diamond(10.0)).await;
    let (s, v) = srv.call("POST", "/v1/sessions", Some(diamond(10.0))).await;
    assert_eq!((s, v["code"].as_str(), v["field"].as_str()), (503, Some("over_budget"), Some("vehicles")), "{v}");
    assert_eq!(srv.call("DELETE", &format!("/v1/sessions/{a}"), None).await.0, 204);
    let c = srv.create(diamond(10.0)).await;
    // Obstacles: two over all sessions.
    let circle = json!({ "type": "circle", "center": { "x": 50, "y": 50 }, "radius": 1 });
    assert_eq!(srv.call("POST", &format!("/v1/sessions/{c}/obstacles"), Some(circle.clone())).await.0, 201);
    assert_eq!(srv.call("POST", &format!("/v1/sessions/{c}/obstacles"), Some(circle.clone())).await.0, 201);
    let (s, v) = srv.call("POST", &format!("/v1/sessions/{c}/obstacles"), Some(circle.clone())).await;
    assert_eq!((s, v["code"].as_str(), v["field"].as_str()), (503, Some("over_budget"), Some("obstacles")), "{v}");
    let mut ws = srv.ws(&format!("/v1/sessions/{c}/ws")).await;
    ws.send(json!({ "type": "add_obstacle", "request_id": 1, "obstacle": circle })).await;
    let r = ws.reply_to(&json!(1), Duration::from_secs(5)).await;
    assert_eq!((r["type"].as_str(), r["code"].as_str()), (Some("error"), Some("over_budget")), "{r}");
    srv.stop().await;

    // Creation: one a second per address, in bursts of two.
    let mut cfg = test_config();
    cfg.limits.session_creates_per_second = 1.0;
    let mut srv = TestServer::start(cfg).await;
    let mut statuses = Vec::new();
    for _ in 0..4 {
        statuses.push(srv.call("POST", "/v1/sessions", Some(diamond(10.0))).await);
    }
    assert_eq!(statuses.iter().filter(|(s, _)| *s == 201).count(), 2, "{statuses:?}");
    let refused = statuses.iter().find(|(s, _)| *s == 429).expect("a refused creation");
    assert_eq!(refused.1["code"], "rate_limited");
    // With when to try again, for clients that back off by themselves.
    let again = srv.http.post(srv.url("/v1/sessions")).json(&diamond(10.0)).send().await.unwrap();
    assert_eq!(
        (again.status().as_u16(), again.headers().get("retry-after").map(|v| v.to_str().unwrap().to_string())),
        (429, Some("1".to_string()))
    );
    assert_eq!(srv.get("/v1/sessions").await.as_array().unwrap().len(), 2);
    srv.stop().await;
}

/// `GET /v1/auth` tells a client what its token may do, so that a
/// dashboard shows only the controls that would be accepted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_can_ask_what_its_token_allows() {
    let srv = TestServer::start(secured()).await;
    for (token, role) in [(VIEWER, "viewer"), (OPERATOR, "operator"), (ADMIN, "admin")] {
        let (s, v, _) = call(&srv, "GET", "/v1/auth", Some(token), None).await;
        assert_eq!((s, v["role"].as_str(), v["tokens_required"].as_bool()), (200, Some(role), Some(true)), "{v}");
    }
    let (s, v, _) = call(&srv, "GET", "/v1/auth", None, None).await;
    assert_eq!((s, v["code"].as_str()), (401, Some("unauthorized")), "{v}");
    let (s, _, _) = call(&srv, "GET", "/v1/auth", Some("not-a-token-of-ours-at-all"), None).await;
    assert_eq!(s, 401);
    // A server with no tokens: everyone is admin.
    let open = TestServer::start(test_config()).await;
    let v = open.get("/v1/auth").await;
    assert_eq!((v["role"].as_str(), v["tokens_required"].as_bool()), (Some("admin"), Some(false)), "{v}");
}
