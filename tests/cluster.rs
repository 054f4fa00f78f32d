//! `formation-server` nodes as a cluster on NATS. Every test
//! starts Debian's `nats-server` with JetStream and three nodes, as
//! separate processes on loopback, and talks to them as a user would.

mod cluster_harness;
mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use serde_json::{json, Value};
use tokio_tungstenite::tungstenite::Message;

use cluster_harness::{metric, Cluster, Node};
use common::eventually;

const SEC: Duration = Duration::from_secs(1);

/// Paused small sessions: placement, not stepping, is what is measured.
fn small_paused() -> Value {
    json!({ "preset": "paper-fig6-diamond", "paused": true, "record": false })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn placement_spreads_300_sessions_within_ten_percent_per_node() {
    let c = Cluster::start(3, &[]).await;
    // Through every node at once, two clients each.
    let clients = (0..6).map(|k| {
        let c = &c;
        async move {
            let node = &c.nodes[k % 3];
            let mut made = Vec::new();
            for _ in 0..50 {
                made.push(c.create(node, small_paused()).await);
            }
            made
        }
    });
    let made: Vec<(u64, String)> = futures_util::future::join_all(clients).await.into_iter().flatten().collect();
    assert_eq!(made.len(), 300);
    let ids: BTreeSet<u64> = made.iter().map(|(id, _)| *id).collect();
    assert_eq!(ids.len(), 300, "ids are unique across the cluster");
    let mut per_node: BTreeMap<&str, usize> = BTreeMap::new();
    for (_, n) in &made {
        *per_node.entry(n.as_str()).or_default() += 1;
    }
    for name in ["a", "b", "c"] {
        let n = per_node.get(name).copied().unwrap_or(0);
        assert!((90..=110).contains(&n), "node {name} got {n} of 300 sessions: {per_node:?}");
    }
    // Every node lists the whole cluster, each session with its node.
    for node in &c.nodes {
        let list = c.get(node, "/v1/sessions").await;
        let listed: BTreeMap<u64, String> = list
            .as_array()
            .unwrap()
            .iter()
            .map(|s| (s["id"].as_u64().unwrap(), s["node"].as_str().unwrap().to_string()))
            .collect();
        let expected: BTreeMap<u64, String> = made.iter().cloned().collect();
        assert_eq!(listed, expected, "GET /v1/sessions on {}", node.name);
    }
    // And the cluster's page agrees.
    let info = c.get(&c.nodes[0], "/v1/cluster").await;
    assert_eq!(info["node"], "a");
    let counts: BTreeMap<String, usize> = info["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| (n["node"].as_str().unwrap().to_string(), n["sessions"].as_u64().unwrap() as usize))
        .collect();
    assert_eq!(counts, per_node.iter().map(|(k, v)| (k.to_string(), *v)).collect::<BTreeMap<_, _>>());
}

/// A session run by one node, and another node that does not run it.
async fn remote_session(c: &Cluster, spec: Value) -> (u64, &Node, &Node) {
    for _ in 0..6 {
        let (id, owner) = c.create(&c.nodes[0], spec.clone()).await;
        if owner != "a" {
            return (id, c.node(&owner), &c.nodes[0]);
        }
    }
    panic!("placement never chose another node");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_route_works_through_a_node_that_does_not_run_the_session() {
    let c = Cluster::start(3, &["--record-rate-hz", "20"]).await;
    let (id, owner, edge) = remote_session(&c, json!({ "preset": "paper-fig6-diamond", "rate_hz": 50 })).await;
    assert_ne!(owner.name, edge.name);
    let path = |p: &str| format!("/v1/sessions/{id}{p}");

    // Reads.
    let info = c.get(edge, &path("")).await;
    assert_eq!((info["id"].as_u64(), info["node"].as_str()), (Some(id), Some(owner.name.as_str())));
    let state = c.get(edge, &path("/state")).await;
    assert_eq!(state["vehicles"].as_array().unwrap().len(), 4);
    assert!(c.get(edge, &path("/leader")).await["position"]["x"].is_f64());

    // Commands, answered by the owner with their ticks.
    let (s, v) = c.call(edge, "PATCH", &path(""), Some(json!({ "paused": true }))).await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["status"], "paused");
    let before = c.get(owner, &path("")).await["tick"].as_u64().unwrap();
    let (s, v) = c.call(edge, "POST", &path("/advance"), Some(json!({ "steps": 25 }))).await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["tick"].as_u64(), Some(before + 25), "{v}");
    assert_eq!(c.get(owner, &path("")).await["tick"].as_u64(), Some(before + 25), "the owner stepped");
    let (s, v) =
        c.call(edge, "PUT", &path("/leader"), Some(json!({ "mode": "go_to", "target": { "x": 30, "y": 10 } }))).await;
    assert_eq!(s, 200, "{v}");
    assert!(v["tick"].is_u64());
    let (s, v) = c
        .call(
            edge,
            "POST",
            &path("/obstacles"),
            Some(json!({ "type": "circle", "center": { "x": 20, "y": 5 }, "radius": 2 })),
        )
        .await;
    assert_eq!(s, 201, "{v}");
    let oid = v["obstacle"]["id"].as_u64().unwrap();
    assert_eq!(c.get(edge, &path(&format!("/obstacles/{oid}"))).await["radius"], 2.0);
    let (s, v) = c
        .call(
            edge,
            "PUT",
            &path(&format!("/obstacles/{oid}")),
            Some(json!({ "type": "circle", "center": { "x": 20, "y": 5 }, "radius": 3 })),
        )
        .await;
    assert_eq!(s, 200, "{v}");
    let (s, v) =
        c.call(edge, "POST", &path(&format!("/obstacles/{oid}/move")), Some(json!({ "by": { "x": 1, "y": 0 } }))).await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(c.get(owner, &path(&format!("/obstacles/{oid}"))).await["center"]["x"], 21.0);
    assert_eq!(c.get(edge, &path("/obstacles")).await.as_array().unwrap().len(), 1);
    let (s, _) = c.call(edge, "DELETE", &path(&format!("/obstacles/{oid}")), None).await;
    assert_eq!(s, 200);
    // Bad input gets the owner's own answer, naming the field.
    let (s, v) = c.call(edge, "PATCH", &path(""), Some(json!({ "rate_hz": -1 }))).await;
    assert_eq!(s, 422, "{v}");
    assert_eq!(v["field"], "rate_hz");
    let (s, v) = c.call(edge, "PATCH", &path(""), Some(json!({ "no_such_field": 1 }))).await;
    assert_eq!(s, 400, "{v}");
    let (s, _) = c.call(edge, "PATCH", &path(""), Some(json!({ "paused": false }))).await;
    assert_eq!(s, 200);

    // Our WebSocket through the edge: the description, frames, a command
    // and its ack.
    let (mut ws, _) = tokio_tungstenite::connect_async(edge.ws_url(&path("/ws?frame_rate_hz=20"))).await.unwrap();
    let first = next_json(&mut ws).await;
    assert_eq!(first["type"], "description", "{first}");
    assert_eq!(first["session"]["node"], owner.name.as_str());
    let mut ticks = Vec::new();
    while ticks.len() < 5 {
        let m = next_json(&mut ws).await;
        if m["type"] == "state" {
            ticks.push(m["tick"].as_u64().unwrap());
        }
    }
    assert!(ticks.windows(2).all(|w| w[1] > w[0]), "{ticks:?}");
    ws.send(Message::Text(
        json!({ "type": "set_leader", "request_id": "via-edge", "leader": { "mode": "hold" } }).to_string().into(),
    ))
    .await
    .unwrap();
    let ack = loop {
        let m = next_json(&mut ws).await;
        if m["request_id"] == "via-edge" {
            break m;
        }
    };
    assert_eq!(ack["type"], "ack", "{ack}");
    ws.close(None).await.unwrap();

    // Foxglove's WebSocket through the edge, with its subprotocol.
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let mut req = edge.ws_url(&path("/foxglove")).into_client_request().unwrap();
    req.headers_mut().insert("Sec-WebSocket-Protocol", "foxglove.websocket.v1".parse().unwrap());
    let (mut fox, resp) = tokio_tungstenite::connect_async(req).await.unwrap();
    assert_eq!(resp.headers()["sec-websocket-protocol"], "foxglove.websocket.v1");
    let hello = next_json(&mut fox).await;
    assert_eq!(hello["op"], "serverInfo", "{hello}");
    let advertise = next_json(&mut fox).await;
    assert_eq!(advertise["op"], "advertise", "{advertise}");
    let channel =
        advertise["channels"].as_array().unwrap().iter().find(|ch| ch["topic"] == "/vehicles").unwrap()["id"].clone();
    fox.send(Message::Text(
        json!({ "op": "subscribe", "subscriptions": [{ "id": 1, "channelId": channel }] }).to_string().into(),
    ))
    .await
    .unwrap();
    let data = loop {
        match tokio::time::timeout(10 * SEC, fox.next()).await.unwrap().unwrap().unwrap() {
            // Time messages (opcode 2) come too.
            Message::Binary(b) if b[0] == 1 => break b,
            _ => continue,
        }
    };
    assert_eq!(data[0], 1, "message data (opcode 1)");
    fox.close(None).await.unwrap();

    // Its recording, downloaded through the edge: the owner's file, whole
    // and in a range.
    let (s, _) = c.call(edge, "DELETE", &path(""), None).await;
    assert_eq!(s, 204);
    let recording = eventually("the recording finishes", 15 * SEC, || async {
        let list = c.get(edge, "/v1/recordings").await;
        list.as_array().unwrap().iter().find(|r| r["session"].as_u64() == Some(id) && r["state"] == "finished").cloned()
    })
    .await;
    assert_eq!(recording["node"], owner.name.as_str());
    let name = recording["name"].as_str().unwrap();
    let on_disk = std::fs::read(owner.recordings.join(name)).unwrap();
    let whole = c.http.get(edge.url(&format!("/v1/recordings/{name}"))).send().await.unwrap();
    assert_eq!(whole.status(), 200);
    assert_eq!(
        whole.bytes().await.unwrap().as_ref(),
        &on_disk[..],
        "the download through the edge is the owner's file"
    );
    let part =
        c.http.get(edge.url(&format!("/v1/recordings/{name}"))).header("Range", "bytes=8-107").send().await.unwrap();
    assert_eq!(part.status(), 206);
    assert_eq!(part.headers()["content-range"], format!("bytes 8-107/{}", on_disk.len()).as_str());
    assert_eq!(part.bytes().await.unwrap().as_ref(), &on_disk[8..108]);

    // Gone everywhere.
    for node in &c.nodes {
        let (s, v) = c.call(node, "GET", &path(""), None).await;
        assert_eq!(s, 404, "{} still has it: {v}", node.name);
    }
    let (s, v) = c.call(edge, "GET", "/v1/recordings/no-such-recording.mcap", None).await;
    assert_eq!(s, 404, "{v}");
    let text = c.http.get(edge.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(metric(&text, "formation_cluster_forwarded_requests_total").unwrap() >= 15.0, "{text}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_and_foreign_messages_on_the_cluster_subjects_are_rejected_and_counted() {
    let c = Cluster::start(3, &[]).await;
    let a = &c.nodes[0];
    let nats = async_nats::connect(c.nats.url()).await.unwrap();
    let rejected = |text: &str, reason: &str| {
        metric(text, &format!("formation_cluster_rejected_messages_total{{reason=\"{reason}\"}}")).unwrap()
    };
    let before = c.http.get(a.url("/metrics")).send().await.unwrap().text().await.unwrap();

    // Pipe frames: not a pipe name, not a frame, a frame for no pipe.
    nats.publish("formation.pipe.a.garbage", "hello".into()).await.unwrap();
    nats.publish("formation.pipe.a.b.1", bytes::Bytes::from_static(b"\xff\x00")).await.unwrap();
    let mut data = vec![2u8];
    data.extend_from_slice(&0u64.to_le_bytes());
    data.extend_from_slice(b"GET / HTTP/1.1\r\n\r\n");
    nats.publish("formation.pipe.a.b.999999", data.into()).await.unwrap();
    // An opening whose client address is not one.
    nats.publish("formation.pipe.a.x.5", bytes::Bytes::from_static(b"\x01not-an-address")).await.unwrap();
    // Records in the buckets that are not ours.
    let js = async_nats::jetstream::new(nats.clone());
    let nodes = js.get_key_value("formation_nodes").await.unwrap();
    nodes.put("intruder", "{\"not\": \"a node\"}".into()).await.unwrap();
    nodes.put("liar", serde_json::to_vec(&json!({ "node": "someone-else", "version": "0", "capacity": 5, "sessions": 0, "draining": false, "started_at_ms": 0 })).unwrap().into()).await.unwrap();
    let sessions = js.get_key_value("formation_sessions").await.unwrap();
    sessions.put("not-an-id", "{}".into()).await.unwrap();
    sessions.put("123456", "not json".into()).await.unwrap();
    // A question with no reply subject.
    nats.publish("formation.node.a.recording", "x.mcap".into()).await.unwrap();
    nats.flush().await.unwrap();

    eventually("every foreign message is counted", 10 * SEC, || async {
        let after = c.http.get(a.url("/metrics")).send().await.unwrap().text().await.unwrap();
        let grew = |r: &str| rejected(&after, r) - rejected(&before, r);
        (grew("malformed") >= 4.0 && grew("unknown_pipe") >= 1.0 && grew("foreign") >= 4.0).then_some(())
    })
    .await;
    // None of it is taken for a node, and the cluster works on.
    let info = c.get(a, "/v1/cluster").await;
    let names: BTreeSet<&str> = info["nodes"].as_array().unwrap().iter().map(|n| n["node"].as_str().unwrap()).collect();
    assert_eq!(names, BTreeSet::from(["a", "b", "c"]));
    let (id, owner) = c.create(a, small_paused()).await;
    for node in &c.nodes {
        let v = c.get(node, &format!("/v1/sessions/{id}")).await;
        assert_eq!(v["node"], owner.as_str());
    }
    assert_eq!(c.call(a, "GET", "/v1/sessions/123456", None).await.0, 404);
}

async fn next_json<S>(ws: &mut S) -> Value
where
    S: futures_util::Stream<Item = Result<Message, tokio_tungstenite::tungstenite::Error>> + Unpin,
{
    loop {
        match tokio::time::timeout(10 * SEC, ws.next())
            .await
            .expect("a message within 10 s")
            .expect("the socket is open")
            .unwrap()
        {
            Message::Text(t) => return serde_json::from_str(&t).unwrap(),
            _ => continue,
        }
    }
}

/// A command sent through `node`, and the tick its answer gives (the
/// first tick whose state reflects it).
async fn command(c: &Cluster, node: &Node, method: &str, path: &str, body: Value) -> u64 {
    let (s, v) = c.call(node, method, path, Some(body.clone())).await;
    assert!(s == 200 || s == 201, "{method} {path} {body}: {s} {v}");
    v["tick"].as_u64().unwrap_or_else(|| panic!("no tick in {v}"))
}

/// The commands a test sends to one session, with their ticks.
#[derive(Default, Clone)]
struct Schedule {
    commands: Vec<(u64, String, String, Value)>,
}

impl Schedule {
    async fn send(&mut self, c: &Cluster, node: &Node, id: u64, method: &str, sub: &str, body: Value) {
        let tick = command(c, node, method, &format!("/v1/sessions/{id}{sub}"), body.clone()).await;
        self.commands.push((tick, method.to_string(), sub.to_string(), body));
    }
}

/// Changes a running session's gains, at a tick known for sure: paused
/// (at tick `p`), the change applies at `p + 1`, then it runs on.
async fn change_gains(c: &Cluster, node: &Node, id: u64, schedule: &mut Schedule) {
    let p = pause_and_read(c, node, id).await["tick"].as_u64().unwrap();
    let (s, v) = c.call(node, "PATCH", &format!("/v1/sessions/{id}"), Some(json!({ "gains": { "k_f": 1.2 } }))).await;
    assert_eq!(s, 200, "{v}");
    schedule.commands.push((p + 1, "PATCH".into(), "".into(), json!({ "gains": { "k_f": 1.2 } })));
    let (s, v) = c.call(node, "PATCH", &format!("/v1/sessions/{id}"), Some(json!({ "paused": false }))).await;
    assert_eq!(s, 200, "{v}");
}

/// The vehicles of an uninterrupted run of `spec` with the same commands
/// at the same ticks, at tick `until`: a paused session on `node`
/// advanced to just before each command's tick, given the command, and
/// advanced to `until` at the end.
async fn control_run(c: &Cluster, node: &Node, spec: &Value, schedule: &Schedule, until: u64) -> Value {
    let mut spec = spec.clone();
    spec["paused"] = json!(true);
    let (id, _) = c.create(node, spec).await;
    let mut at = 0u64;
    for (tick, method, sub, body) in &schedule.commands {
        assert!(*tick >= 1, "{method} {sub} {body} at tick {tick}");
        let before = tick - 1;
        if before > at {
            let (s, v) = c
                .call(node, "POST", &format!("/v1/sessions/{id}/advance"), Some(json!({ "steps": before - at })))
                .await;
            assert_eq!(s, 200, "{v}");
            at = before;
        }
        let t = command(c, node, method, &format!("/v1/sessions/{id}{sub}"), body.clone()).await;
        // A PATCH answers with the session's tick, which the change
        // first shows in the next.
        let applied = if method == "PATCH" { t + 1 } else { t };
        assert_eq!(applied, *tick, "the control takes {method} {sub} at the same tick");
    }
    if until > at {
        let (s, v) =
            c.call(node, "POST", &format!("/v1/sessions/{id}/advance"), Some(json!({ "steps": until - at }))).await;
        assert_eq!(s, 200, "{v}");
    }
    let state = c.get(node, &format!("/v1/sessions/{id}/state")).await;
    assert_eq!(state["tick"].as_u64(), Some(until));
    let _ = c.call(node, "DELETE", &format!("/v1/sessions/{id}"), None).await;
    state["vehicles"].clone()
}

/// Pauses session `id` and returns its state then.
async fn pause_and_read(c: &Cluster, node: &Node, id: u64) -> Value {
    let (s, v) = c.call(node, "PATCH", &format!("/v1/sessions/{id}"), Some(json!({ "paused": true }))).await;
    assert_eq!(s, 200, "{v}");
    c.get(node, &format!("/v1/sessions/{id}/state")).await
}

/// Waits until every session in `ids` runs on a node other than `gone`,
/// as `via` sees it; returns how long that took.
async fn wait_moved(c: &Cluster, via: &Node, ids: &[u64], gone: &str, within: Duration) -> Duration {
    let t = std::time::Instant::now();
    let what = format!("the sessions of {gone} run again elsewhere");
    eventually(&what, within, || async {
        for id in ids {
            let (s, v) = c.call(via, "GET", &format!("/v1/sessions/{id}"), None).await;
            if !(s == 200 && v["node"] != gone && v["status"] != "ended") {
                return None;
            }
        }
        Some(())
    })
    .await;
    t.elapsed()
}

type Viewer = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// Through `via`, which runs none of them: steers each session of `ids`
/// (a go-to, an obstacle, new gains), pauses the first where it is, and
/// watches the second on our WebSocket (with `query`). Their schedules,
/// the first's tick, and the viewer after its description.
async fn steer_pause_and_watch(
    c: &Cluster,
    via: &Node,
    ids: &[u64],
    query: &str,
) -> (BTreeMap<u64, Schedule>, u64, Viewer) {
    let mut schedules: BTreeMap<u64, Schedule> = BTreeMap::new();
    for (k, id) in ids.iter().enumerate() {
        let s = schedules.entry(*id).or_default();
        s.send(
            c,
            via,
            *id,
            "PUT",
            "/leader",
            json!({ "mode": "go_to", "target": { "x": 20 + 5 * k, "y": 10 - 5 * k as i64 } }),
        )
        .await;
        s.send(
            c,
            via,
            *id,
            "POST",
            "/obstacles",
            json!({ "type": "circle", "center": { "x": 12, "y": 6 }, "radius": 1.5 }),
        )
        .await;
        change_gains(c, via, *id, s).await;
    }
    let paused_at = pause_and_read(c, via, ids[0]).await["tick"].as_u64().unwrap();
    let (mut ws, _) =
        tokio_tungstenite::connect_async(via.ws_url(&format!("/v1/sessions/{}/ws{query}", ids[1]))).await.unwrap();
    assert_eq!(next_json(&mut ws).await["type"], "description");
    (schedules, paused_at, ws)
}

fn running(rate: f64) -> Value {
    json!({ "preset": "paper-fig8b-triangle", "rate_hz": rate, "record": false })
}

/// Creates sessions through `a` until `node` runs `n` of them (every node
/// gets its share by placement); returns them all, with their nodes.
async fn sessions_on(c: &Cluster, node: &str, n: usize, spec: &Value) -> Vec<(u64, String)> {
    let mut all = Vec::new();
    while all.iter().filter(|(_, o): &&(u64, String)| o == node).count() < n {
        all.push(c.create(&c.nodes[0], spec.clone()).await);
        assert!(all.len() < 10 * n, "placement never chose {node}");
    }
    all
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_of_a_killed_node_run_again_elsewhere_within_5_s_bit_identical_to_a_control_run() {
    let mut c = Cluster::start(3, &["--fault-injection"]).await;
    let spec = running(20.0);
    let all = sessions_on(&c, "b", 4, &spec).await;
    let mut victims: Vec<u64> = all.iter().filter(|(_, n)| n == "b").map(|(id, _)| *id).collect();
    let a = &c.nodes[0];
    // One of them fails (a panic in its task): it is not brought back.
    let failed = victims.pop().unwrap();
    let (s, v) = c.call(a, "POST", &format!("/v1/sessions/{failed}/fault"), None).await;
    assert_eq!(s, 202, "{v}");
    eventually("the fault fails the session", 5 * SEC, || async {
        (c.get(a, &format!("/v1/sessions/{failed}")).await["status"] == "failed").then_some(())
    })
    .await;
    // Commands to each, through a node that does not run it.
    let (mut schedules, paused_at, mut ws) = steer_pause_and_watch(&c, a, &victims, "").await;
    let (paused_id, watched) = (victims[0], victims[1]);
    tokio::time::sleep(Duration::from_millis(1500)).await;

    c.node_mut("b").kill();
    let a = &c.nodes[0];
    let took = wait_moved(&c, a, &victims, "b", 5 * SEC).await;
    eprintln!("the sessions of the killed node ran again elsewhere after {took:?}");
    // The viewer is told by the node it is connected to (1012: reconnect);
    // it reconnects, through the same node.
    let code = tokio::time::timeout(15 * SEC, async {
        loop {
            match ws.next().await {
                Some(Ok(Message::Close(f))) => break f.map(|f| u16::from(f.code)),
                None | Some(Err(_)) => break None,
                _ => continue,
            }
        }
    })
    .await
    .expect("the viewer was told within 15 s");
    assert_eq!(code, Some(1012));
    let (mut ws, _) = tokio_tungstenite::connect_async(a.ws_url(&format!("/v1/sessions/{watched}/ws"))).await.unwrap();
    let d = next_json(&mut ws).await;
    assert_eq!(d["type"], "description");
    assert_ne!(d["session"]["node"], "b");
    loop {
        if next_json(&mut ws).await["type"] == "state" {
            break;
        }
    }
    drop(ws);

    // The paused one is where it was.
    let state = c.get(a, &format!("/v1/sessions/{paused_id}/state")).await;
    assert_eq!(state["tick"].as_u64(), Some(paused_at), "the paused session came back at its tick");
    // The others run on; a command after the restore, then they are
    // paused and compared with a run that was never interrupted.
    for id in victims.iter().filter(|id| **id != paused_id) {
        schedules
            .get_mut(id)
            .unwrap()
            .send(&c, a, *id, "PUT", "/leader", json!({ "mode": "go_to", "target": { "x": 0, "y": 30 } }))
            .await;
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    for id in &victims {
        let state = if *id == paused_id {
            c.get(a, &format!("/v1/sessions/{id}/state")).await
        } else {
            pause_and_read(&c, a, *id).await
        };
        let tick = state["tick"].as_u64().unwrap();
        let control = control_run(&c, a, &spec, &schedules[id], tick).await;
        assert_eq!(state["vehicles"], control, "session {id} at tick {tick} differs from the uninterrupted run");
    }
    let (mut restored, mut refused) = (0.0, 0.0);
    for n in ["a", "c"] {
        let text = c.http.get(c.node(n).url("/metrics")).send().await.unwrap().text().await.unwrap();
        restored += metric(&text, "formation_cluster_sessions_restored_total").unwrap();
        refused += metric(&text, "formation_cluster_restore_failures_total").unwrap();
    }
    assert_eq!((restored, refused), (victims.len() as f64, 1.0));
    // The failed one is gone from the cluster, not running again.
    for node in [&c.nodes[0], c.node("c")] {
        let (s, v) = c.call(node, "GET", &format!("/v1/sessions/{failed}"), None).await;
        assert_eq!(s, 404, "{v}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_node_told_to_stop_hands_its_sessions_over_with_no_tick_lost() {
    let mut c = Cluster::start(3, &[]).await;
    let spec = running(20.0);
    let all = sessions_on(&c, "c", 3, &spec).await;
    let leaving: Vec<u64> = all.iter().filter(|(_, n)| n == "c").map(|(id, _)| *id).collect();
    let a = &c.nodes[0];
    let (schedules, paused_at, mut ws) = steer_pause_and_watch(&c, a, &leaving, "?frame_rate_hz=20").await;
    let (paused_id, watched) = (leaving[0], leaving[1]);
    tokio::time::sleep(Duration::from_millis(500)).await;

    let node_c = c.node_mut("c");
    let exited = tokio::task::block_in_place(|| node_c.terminate(30 * SEC));
    assert!(exited, "node c did not exit cleanly");
    let a = &c.nodes[0];
    // Handed over before it exited: already elsewhere.
    wait_moved(&c, a, &leaving, "c", 2 * SEC).await;
    // The viewer was told to reconnect (1012), after the last state the
    // leaving node computed.
    let mut last_seen = 0;
    let code = tokio::time::timeout(10 * SEC, async {
        loop {
            match ws.next().await {
                Some(Ok(Message::Text(t))) => {
                    let m: Value = serde_json::from_str(&t).unwrap();
                    assert_ne!(m["event"]["kind"], "session_ended", "a moving session has not ended");
                    if m["type"] == "state" {
                        last_seen = m["tick"].as_u64().unwrap();
                    }
                }
                Some(Ok(Message::Close(f))) => break f.map(|f| u16::from(f.code)),
                None | Some(Err(_)) => break None,
                _ => {}
            }
        }
    })
    .await
    .expect("the viewer was told");
    assert_eq!(code, Some(1012), "close code");
    let (mut ws, _) =
        tokio_tungstenite::connect_async(a.ws_url(&format!("/v1/sessions/{watched}/ws?frame_rate_hz=20")))
            .await
            .unwrap();
    assert_ne!(next_json(&mut ws).await["session"]["node"], "c");
    let first = loop {
        let m = next_json(&mut ws).await;
        if m["type"] == "state" {
            break m["tick"].as_u64().unwrap();
        }
    };
    assert!(first >= last_seen, "the session went back in time: {first} after {last_seen}");
    drop(ws);
    // The paused one is at its very tick; the others match a run that was
    // never handed over.
    let state = c.get(a, &format!("/v1/sessions/{paused_id}/state")).await;
    assert_eq!(state["tick"].as_u64(), Some(paused_at));
    for id in &leaving {
        let state = if *id == paused_id { state.clone() } else { pause_and_read(&c, a, *id).await };
        let tick = state["tick"].as_u64().unwrap();
        let control = control_run(&c, a, &spec, &schedules[id], tick).await;
        assert_eq!(state["vehicles"], control, "session {id} at tick {tick} differs from the uninterrupted run");
    }
    let log = c.node("c").log_text();
    assert!(log.contains(&format!("moved={} left=0", leaving.len())), "{log}");
}

/// Each session's tick, asked of the node that runs it: no NATS in between.
async fn ticks_on_owners(c: &Cluster, made: &[(u64, String)]) -> Vec<u64> {
    let mut out = Vec::new();
    for (id, node) in made {
        out.push(c.get(c.node(node), &format!("/v1/sessions/{id}")).await["tick"].as_u64().unwrap());
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_cluster_survives_a_restart_of_nats() {
    let mut c = Cluster::start(3, &[]).await;
    let made: Vec<(u64, String)> = {
        let mut v = Vec::new();
        for _ in 0..6 {
            v.push(c.create(&c.nodes[0], running(20.0)).await);
        }
        v
    };
    let before = ticks_on_owners(&c, &made).await;
    tokio::task::block_in_place(|| c.nats.restart(3 * SEC));
    // While NATS was away, every session ran on.
    let during = ticks_on_owners(&c, &made).await;
    assert!(before.iter().zip(&during).all(|(b, d)| d > b), "{before:?} {during:?}");
    // The nodes find each other again, and nothing moved.
    c.wait_for_nodes(3).await;
    tokio::time::sleep(Duration::from_secs(6)).await;
    for node in &c.nodes {
        let list = c.get(node, "/v1/sessions").await;
        let listed: BTreeMap<u64, String> = list
            .as_array()
            .unwrap()
            .iter()
            .map(|s| (s["id"].as_u64().unwrap(), s["node"].as_str().unwrap().to_string()))
            .collect();
        assert_eq!(listed, made.iter().cloned().collect::<BTreeMap<_, _>>(), "as {} lists them", node.name);
    }
    // Each session still runs once, where it did.
    for node in &c.nodes {
        let text = c.http.get(node.url("/metrics")).send().await.unwrap().text().await.unwrap();
        assert_eq!(metric(&text, "formation_cluster_sessions_restored_total"), Some(0.0), "{}", node.name);
        assert!(metric(&text, "formation_cluster_nats_reconnects_total").unwrap() >= 1.0);
    }
    // Through other nodes again, and new sessions too.
    for (id, node) in &made {
        let edge = c.nodes.iter().find(|n| &n.name != node).unwrap();
        let v = c.get(edge, &format!("/v1/sessions/{id}/state")).await;
        assert!(v["tick"].as_u64().unwrap() > 0);
    }
    let (id, _) = c.create(&c.nodes[1], small_paused()).await;
    assert_eq!(c.get(&c.nodes[2], &format!("/v1/sessions/{id}")).await["id"].as_u64(), Some(id));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nodes_join_a_nats_that_asks_for_credentials_and_say_why_when_they_cannot() {
    let nats = cluster_harness::Nats::start_with(&["--user", "formation", "--pass", "s3cret-pass"]);
    let good = format!("nats://formation:s3cret-pass@127.0.0.1:{}", nats.port);
    let a = Node::start("a", &good, &[]);
    let b = Node::start("b", &good, &[]);
    let http = reqwest::Client::new();
    cluster_harness::wait_for_nodes(&http, &[&a, &b], 2).await;
    let r = http.post(a.url("/v1/sessions")).json(&small_paused()).send().await.unwrap();
    assert_eq!(r.status(), 201);
    // The wrong password: the node exits at once, saying so, and does not
    // print the password.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_formation-server"))
        .args(["--listen", "127.0.0.1:0", "--node-name", "c", "--no-demo", "--no-record"])
        .args(["--nats-url", &format!("nats://formation:wrong-pass@127.0.0.1:{}", nats.port)])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("could not reach NATS at nats://***@127.0.0.1"), "{err}");
    assert!(!err.contains("wrong-pass"), "{err}");
    // A second node of a name that is taken is refused.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_formation-server"))
        .args(["--listen", "127.0.0.1:0", "--node-name", "a", "--no-demo", "--no-record", "--nats-url", &good])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("another live node is named \"a\""),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Foxglove's own client library (npm `@foxglove/ws-protocol`, in
/// `tests/readers/foxglove_client.cjs`) through a node that does not run
/// the session: channels, data, teleop, a published goal, parameters and
/// bad messages, as tests/foxglove.rs checks them on a server alone.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foxglove_s_own_client_drives_a_session_through_a_node_that_does_not_run_it() {
    let c = Cluster::start(3, &[]).await;
    let (id, owner, edge) = remote_session(&c, json!({ "preset": "paper-fig6-diamond", "rate_hz": 20 })).await;
    let obstacle = json!({ "type": "circle", "center": { "x": -30, "y": -30 }, "radius": 2 });
    assert_eq!(c.call(edge, "POST", &format!("/v1/sessions/{id}/obstacles"), Some(obstacle)).await.0, 201);
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/readers/foxglove_client.cjs");
    let base = edge.url("");
    let out = tokio::task::spawn_blocking(move || {
        std::process::Command::new("node").arg(script).arg(base).arg(id.to_string()).arg("live").output()
    })
    .await
    .unwrap()
    .expect("node runs (.ci/run installs it and tests/readers' npm packages)");
    assert!(
        out.status.success(),
        "the Foxglove client's checks failed through {} (session on {}):\n{}",
        edge.name,
        owner.name,
        String::from_utf8_lossy(&out.stderr)
    );
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["channels"].as_array().unwrap().len(), 7);
    assert!(report["data"]["vehicles"].as_u64().unwrap() > 5, "{}", report["data"]);
    let t = &report["teleop"];
    assert!(t["tookEffectAtTick"].as_u64().unwrap() <= t["askedAtTick"].as_u64().unwrap() + 3, "{t}");
    let goal = &report["published"]["goal"];
    assert_eq!((goal["x"].as_f64(), goal["y"].as_f64()), (Some(5.0), Some(-3.0)), "{goal}");
    assert_eq!(report["badMessages"].as_array().unwrap().len(), 7, "{}", report["badMessages"]);
    // What it did is the owner's: its leader went where the client sent it.
    let leader = c.get(owner, &format!("/v1/sessions/{id}/leader")).await;
    assert!(leader["mode"].is_object(), "{leader}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nodes_join_a_nats_over_tls_given_its_ca() {
    let dir = cluster_harness::temp_dir("nats-tls");
    let made = rcgen::generate_simple_self_signed(vec!["127.0.0.1".to_string(), "localhost".to_string()]).unwrap();
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert, made.cert.pem()).unwrap();
    std::fs::write(&key, made.key_pair.serialize_pem()).unwrap();
    let nats = cluster_harness::Nats::start_with(&[
        "--tls",
        "--tlscert",
        cert.to_str().unwrap(),
        "--tlskey",
        key.to_str().unwrap(),
    ]);
    let url = format!("tls://127.0.0.1:{}", nats.port);
    let ca = cert.to_str().unwrap();
    let a = Node::start("a", &url, &["--nats-ca", ca]);
    let b = Node::start("b", &url, &["--nats-ca", ca]);
    let http = reqwest::Client::new();
    cluster_harness::wait_for_nodes(&http, &[&a, &b], 2).await;
    // Through the other node, over TLS to NATS and back.
    let r = http.post(a.url("/v1/sessions")).json(&small_paused()).send().await.unwrap();
    assert_eq!(r.status(), 201);
    let id = r.json::<Value>().await.unwrap()["id"].as_u64().unwrap();
    let v: Value = http.get(b.url(&format!("/v1/sessions/{id}/state"))).send().await.unwrap().json().await.unwrap();
    assert_eq!(v["session"].as_u64(), Some(id), "{v}");
    // Without the CA the server's certificate is not trusted: the node
    // says it could not reach NATS, and exits.
    let out = tokio::task::spawn_blocking(move || {
        std::process::Command::new(env!("CARGO_BIN_EXE_formation-server"))
            .args(["--listen", "127.0.0.1:0", "--node-name", "c", "--no-demo", "--no-record", "--nats-url", &url])
            .args(["--nats-connect-timeout", "3"])
            .output()
    })
    .await
    .unwrap()
    .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("could not reach NATS at tls://127.0.0.1"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A NATS with less JetStream storage than the log asks for: the node
/// exits at start saying so and naming the setting, and a node given a
/// log that fits joins.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_nats_with_little_storage_is_named_at_start_and_a_smaller_log_fits() {
    let conf = cluster_harness::temp_dir("small-store").join("nats.conf");
    std::fs::write(&conf, "jetstream { max_file_store: 268435456 }\n").unwrap();
    let nats = cluster_harness::Nats::start_with(&["-c", conf.to_str().unwrap()]);
    let url = nats.url();
    let run = |extra: &[&str]| {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_formation-server"));
        c.args(["--listen", "127.0.0.1:0", "--node-name", "a", "--no-demo", "--no-record", "--nats-url", &url]);
        c.args(["--nats-connect-timeout", "5"]).args(extra);
        c
    };
    // The default, 1 GiB, does not fit in 256 MiB.
    let out = tokio::task::spawn_blocking({
        let mut c = run(&[]);
        move || c.output().unwrap()
    })
    .await
    .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("too little JetStream storage for the cluster's log of 1024 MiB"), "{err}");
    assert!(err.contains("--nats-log-mib"), "{err}");
    // 64 MiB does.
    let a = Node::start("a", &url, &["--nats-log-mib", "64"]);
    let http = reqwest::Client::new();
    cluster_harness::wait_for_nodes(&http, &[&a], 1).await;
    let r = http.post(a.url("/v1/sessions")).json(&small_paused()).send().await.unwrap();
    assert_eq!(r.status(), 201);
    // Out of range, and without --nats-url: refused before connecting.
    let out = run(&["--nats-log-mib", "8"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("nats_log_mib") && err.contains("must be from 16"), "{err}");
}

/// An experiment taken by one node and run by three, through the
/// JetStream work queue: one of the others is killed (SIGKILL) while it
/// runs batches; those go to the nodes left, and the table is the one a
/// server alone computes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_experiment_spread_over_three_nodes_loses_no_run_when_one_is_killed() {
    let nats = cluster_harness::Nats::start();
    let url = nats.url();
    let a = Node::start("a", &url, &[]);
    let b = Node::start("b", &url, &[]);
    let mut c = Node::start("c", &url, &[]);
    let http = reqwest::Client::new();
    cluster_harness::wait_for_nodes(&http, &[&a, &b, &c], 3).await;
    let request = json!({
        "base": { "preset": "paper-fig8b-triangle" },
        "vary": { "params.gains.k_vl": { "from": 0.005, "to": 0.05, "count": 15 } },
        "seeds": 100,
        "until": 200
    });
    // A node may take a moment to make the queue after it joins.
    let info: Value = eventually("an experiment taken", 10 * SEC, || async {
        let r = http.post(a.url("/v1/experiments")).json(&request).send().await.unwrap();
        (r.status() == 201).then_some(r)
    })
    .await
    .json()
    .await
    .unwrap();
    let id = info["id"].as_u64().unwrap();
    assert_eq!(info["runs"], 1500, "{info}");
    // Once c has reported a batch, and while runs are left, c dies.
    let seen: Value = eventually("node c to run a batch", 60 * SEC, || async {
        let v: Value = http.get(a.url(&format!("/v1/experiments/{id}"))).send().await.ok()?.json().await.ok()?;
        let ran = v["nodes"].as_array().is_some_and(|n| n.iter().any(|n| n == "c"));
        ran.then_some(v)
    })
    .await;
    assert_eq!(seen["status"], "running", "the experiment ended before c could be killed: {seen}");
    // The coordinator lists c as soon as it takes c's rows; c counts the
    // batch when the answer is back, a moment later.
    eventually("node c to count its reported batch", 10 * SEC, || async {
        let m = http.get(c.url("/metrics")).send().await.ok()?.text().await.ok()?;
        (metric(&m, "formation_experiment_batches_total{outcome=\"reported\"}")? >= 1.0).then_some(())
    })
    .await;
    c.kill();
    // Read through b, which did not take it: its coordinator answers.
    let done: Value = eventually("the experiment to finish", 120 * SEC, || async {
        let v: Value = http.get(b.url(&format!("/v1/experiments/{id}"))).send().await.ok()?.json().await.ok()?;
        (v["status"] != "running").then_some(v)
    })
    .await;
    assert_eq!(done["status"], "done", "{done}");
    assert_eq!(done["runs_done"], 1500, "{done}");
    let listed: Vec<Value> = http.get(b.url("/v1/experiments")).send().await.unwrap().json().await.unwrap();
    assert!(listed.iter().any(|e| e["id"] == id), "{listed:?}");
    // c's unfinished batches were handed to a or b.
    let mut redelivered = 0.0;
    for n in [&a, &b] {
        let m = http.get(n.url("/metrics")).send().await.unwrap().text().await.unwrap();
        redelivered += metric(&m, "formation_experiment_batches_redelivered_total").unwrap_or(0.0);
    }
    assert!(redelivered >= 1.0, "no batch of c's went to another node");
    let results: Value =
        http.get(b.url(&format!("/v1/experiments/{id}/results"))).send().await.unwrap().json().await.unwrap();
    let mut rows = results["runs"].as_array().unwrap().clone();
    // The same experiment on a server alone.
    let registry = formation_server::registry::Registry::new(common::test_config());
    let alone = formation_server::experiments::Experiments::default();
    let exp = alone.start(serde_json::from_value(request).unwrap(), &registry, Some(2)).unwrap();
    let control = eventually("the control to finish", 300 * SEC, || async {
        (exp.info().status != formation_server::wire::ExperimentStatus::Running).then(|| exp.rows())
    })
    .await;
    let mut control: Vec<Value> = control.into_iter().map(|r| serde_json::to_value(r).unwrap()).collect();
    for r in rows.iter_mut().chain(control.iter_mut()) {
        r.as_object_mut().unwrap().remove("wall_ms");
    }
    assert_eq!(rows.len(), 1500);
    assert!(rows == control, "the cluster's rows differ from a server alone's");
}

/// A session's state and obstacles, through the first node.
async fn state_and_obstacles(c: &Cluster, id: u64) -> (Value, Value) {
    let state = c.get(&c.nodes[0], &format!("/v1/sessions/{id}/state")).await;
    (state, c.get(&c.nodes[0], &format!("/v1/sessions/{id}/obstacles")).await)
}

/// Seek and fork through a node that does not run the session; then that
/// node is killed, and both sessions come back elsewhere as they were: the
/// seek carried out on the parent's log, the fork rebuilt from its own
/// copy of its parent's commands.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn seek_and_fork_work_through_any_node_and_both_survive_the_loss_of_theirs() {
    let mut c = Cluster::start(3, &[]).await;
    let all = sessions_on(&c, "b", 1, &running(20.0)).await;
    let parent = all.iter().find(|(_, n)| n == "b").unwrap().0;
    let a = &c.nodes[0];
    let base = format!("/v1/sessions/{parent}");
    command(&c, a, "PUT", &format!("{base}/leader"), json!({ "mode": "go_to", "target": { "x": 25, "y": 5 } })).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let circle = json!({ "type": "circle", "center": { "x": 12, "y": 6 }, "radius": 1.5 });
    let added = command(&c, a, "POST", &format!("{base}/obstacles"), circle).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    pause_and_read(&c, a, parent).await;
    // Back to before the obstacle, through a.
    let back = added - 1;
    let then = c.get(a, &format!("{base}/state?tick={back}")).await;
    let (s, v) = c.call(a, "POST", &format!("{base}/seek"), Some(json!({ "tick": back }))).await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["to_tick"], back, "{v}");
    assert_eq!(v["commands_dropped"], 2, "the obstacle and the pause went: {v}");
    let now = c.get(a, &format!("{base}/state")).await;
    assert_eq!((&now["tick"], &now["vehicles"]), (&then["tick"], &then["vehicles"]));
    assert_eq!(c.get(a, &format!("{base}/obstacles")).await.as_array().map(Vec::len), Some(0));
    // On from there, with a command the seek did not drop.
    command(&c, a, "PUT", &format!("{base}/leader"), json!({ "mode": "go_to", "target": { "x": 0, "y": 20 } })).await;
    let (s, v) = c.call(a, "POST", &format!("{base}/advance"), Some(json!({ "steps": 60 }))).await;
    assert_eq!(s, 200, "{v}");
    // A fork at a tick after the seek, with changes, through a.
    let at = back + 30;
    let body = json!({
        "tick": at, "paused": true, "gains": { "k_f": 1.3 },
        "obstacles": { "add": [{ "type": "circle", "center": { "x": 3, "y": 12 }, "radius": 1 }] }
    });
    let (s, fork) = c.call(a, "POST", &format!("{base}/fork"), Some(body)).await;
    assert_eq!(s, 201, "{fork}");
    let fid = fork["id"].as_u64().unwrap();
    assert_eq!(fork["node"], "b", "a fork runs beside its parent: {fork}");
    assert_eq!(fork["fork"], json!({ "parent": parent, "tick": at }));
    let (s, v) = c.call(a, "POST", &format!("/v1/sessions/{fid}/advance"), Some(json!({ "steps": 40 }))).await;
    assert_eq!(s, 200, "{v}");
    let (parent_before, fork_before) = (state_and_obstacles(&c, parent).await, state_and_obstacles(&c, fid).await);
    assert_eq!(fork_before.0["tick"], at + 40);
    assert_eq!(fork_before.1.as_array().map(Vec::len), Some(1), "{}", fork_before.1);
    // Their marks in, b goes.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    c.node_mut("b").kill();
    let a = &c.nodes[0];
    wait_moved(&c, a, &[parent, fid], "b", 10 * SEC).await;
    for (id, before) in [(parent, &parent_before), (fid, &fork_before)] {
        let after = state_and_obstacles(&c, id).await;
        assert_eq!(after.0, before.0, "session {id}'s state after its restore");
        assert_eq!(after.1, before.1, "session {id}'s obstacles after its restore");
    }
    let info = c.get(a, &format!("/v1/sessions/{fid}")).await;
    assert_eq!(info["fork"], json!({ "parent": parent, "tick": at }), "{info}");
    assert_eq!(info["status"], "paused", "{info}");
    // The restored sessions' past starts at their restore; forks and seeks
    // go on there.
    let h = c.get(a, &format!("/v1/sessions/{fid}/history")).await;
    assert_eq!(h["first_tick"], at + 40, "{h}");
    let (s, v) =
        c.call(&c.nodes[2], "POST", &format!("/v1/sessions/{fid}/fork"), Some(json!({ "tick": at + 40 }))).await;
    assert_eq!(s, 201, "{v}");
    assert_ne!(v["node"], "b", "{v}");
}
