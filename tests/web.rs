//! The dashboard (clients/web) in a real browser: headless Chromium driven
//! by puppeteer-core (`tests/readers/dashboard.cjs`; `.ci/run` installs
//! both) against a real server with its demo session, each thing it shows
//! and does checked against the server's own state through the API.

mod common;

use std::path::Path;
use std::time::Duration;

use common::{test_config, TestServer};
use serde_json::Value;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_shows_and_steers_the_demo() {
    let mut cfg = test_config();
    cfg.demo = true;
    let srv = TestServer::start(cfg).await;
    // The page for a browser at `/`, the JSON index for anything else.
    let page = srv.http.get(srv.url("/")).header("accept", "text/html").send().await.unwrap();
    assert_eq!(page.headers()["content-type"], "text/html; charset=utf-8");
    assert!(page.headers().contains_key("content-security-policy"));
    assert!(page.text().await.unwrap().contains("web/app.js"));
    assert!(srv.get("/").await["links"]["sessions"].is_string());
    assert_eq!(srv.call("GET", "/web/nope.js", None).await.0, 404);

    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/readers/dashboard.cjs");
    let mut cmd = tokio::process::Command::new("node");
    cmd.arg(&script).arg(srv.url("/")).kill_on_drop(true);
    let out = tokio::time::timeout(Duration::from_secs(120), cmd.output())
        .await
        .expect("the browser run finished within 2 minutes")
        .expect("node runs (.ci/run installs it, Chromium and puppeteer-core)");
    assert!(out.status.success(), "the browser run failed: {}", String::from_utf8_lossy(&out.stderr));
    let report: Value =
        serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)));
    println!("{report}");

    assert_eq!(report["console_errors"], serde_json::json!([]), "the page logged errors");
    // The sessions page lists the demo with its name.
    let demo = srv.get("/v1/sessions").await[0].clone();
    let id = demo["id"].as_u64().unwrap();
    assert_eq!(report["sessions_listed"], serde_json::json!([id]));
    assert!(report["first_row"].as_str().unwrap().contains(demo["name"].as_str().unwrap()), "{}", report["first_row"]);
    // Its view draws every vehicle, painted where the server has it, and moves on.
    let vehicles = demo["vehicles"].as_u64().unwrap();
    assert_eq!(report["vehicles_drawn"].as_u64(), Some(vehicles));
    assert_eq!(report["vehicles_with_paint"].as_u64(), Some(vehicles), "a vehicle's centre is not painted");
    let ticks = report["ticks_drawn"].as_array().unwrap();
    assert!(ticks[1].as_u64() > ticks[0].as_u64(), "the drawn tick did not advance: {ticks:?}");
    assert!(
        report["drawn_beyond_states"].as_f64().unwrap() < 1e-6,
        "a vehicle was drawn off its path between states: {}",
        report["drawn_beyond_states"]
    );
    assert_eq!(report["places_drawn"].as_u64(), Some(vehicles), "the formation's places (ghosts)");
    assert!(report["links"].as_u64().unwrap() > 0);
    assert!(report["obstacles_drawn"].as_u64().unwrap() > 0);
    // Centred on the leader, so the demo never drives out of sight.
    assert_eq!(report["follows"]["checked"], true);
    assert!(report["follows"]["leader_off_centre_px"].as_f64().unwrap() < 0.5, "{}", report["follows"]);
    // A click sent the leader to the point clicked.
    let mode = &report["leader_after_click"];
    assert_eq!(mode["mode"], "go_to", "{mode}");
    let clicked = report["clicked_world"].as_array().unwrap();
    let (dx, dy) = (
        mode["target"]["x"].as_f64().unwrap() - clicked[0].as_f64().unwrap(),
        mode["target"]["y"].as_f64().unwrap() - clicked[1].as_f64().unwrap(),
    );
    assert!(dx.hypot(dy) < 0.5, "the leader went to {mode}, the click was at {clicked:?}");
    // Pause, a single step, resume from the view.
    assert_eq!(report["status_after_pause"], "paused");
    assert_eq!(report["ticks_stepped"], 1);
    assert_eq!(report["status_after_resume"], "running");
    // The arrow key drives the leader right; letting go holds it.
    assert_eq!(report["leader_while_key"]["mode"], "velocity", "{}", report["leader_while_key"]);
    assert!(report["leader_while_key"]["velocity"]["x"].as_f64().unwrap() > 0.0);
    assert_eq!(report["leader_after_key"]["mode"], "hold", "{}", report["leader_after_key"]);
    // Dragging the leader sends it where it was dropped.
    let (drop, mode) = (&report["dropped_world"], &report["leader_after_drag"]);
    assert_eq!(mode["mode"], "go_to");
    let miss = (mode["target"]["x"].as_f64().unwrap() - drop[0].as_f64().unwrap())
        .hypot(mode["target"]["y"].as_f64().unwrap() - drop[1].as_f64().unwrap());
    assert!(miss < 0.5, "dropped at {drop}, sent to {mode}");
    // Drawing a rectangle added that rectangle; dragging it moved it; Delete removed it.
    let r = &report["drawn_rectangle"];
    let (a, b, o) = (&r["drawn_from"], &r["drawn_to"], &r["added"]);
    assert_eq!(o["type"], "rectangle", "{r}");
    let near = |x: &Value, y: f64| (x.as_f64().unwrap() - y).abs() < 0.2;
    assert!(near(&o["center"]["x"], (a[0].as_f64().unwrap() + b[0].as_f64().unwrap()) / 2.0), "{r}");
    assert!(near(&o["center"]["y"], (a[1].as_f64().unwrap() + b[1].as_f64().unwrap()) / 2.0), "{r}");
    assert!(near(&o["half_extents"]["x"], (a[0].as_f64().unwrap() - b[0].as_f64().unwrap()).abs() / 2.0), "{r}");
    let moved = &report["moved_rectangle"];
    let dx = moved["center"]["x"].as_f64().unwrap() - o["center"]["x"].as_f64().unwrap();
    assert!((dx - report["move_expected_dx"].as_f64().unwrap()).abs() < 0.2, "moved by {dx}: {moved}");
    assert_eq!(report["rectangle_deleted"], true);
    // A circle dragged from its centre, a polygon clicked corner by corner.
    let c = &report["drawn_circle"];
    assert_eq!(c["added"]["type"], "circle", "{c}");
    assert!(
        near(&c["added"]["center"]["x"], c["center"][0].as_f64().unwrap())
            && near(&c["added"]["center"]["y"], c["center"][1].as_f64().unwrap()),
        "{c}"
    );
    let radius = c["radius_px"].as_f64().unwrap() / c["scale"].as_f64().unwrap();
    assert!(near(&c["added"]["radius"], radius), "{c}: radius {radius}");
    let p = &report["drawn_polygon"];
    assert_eq!(p["added"]["type"], "polygon", "{p}");
    let same_points = |got: &Value, clicked: &Value| {
        let (got, clicked) = (got.as_array().unwrap(), clicked.as_array().unwrap());
        got.len() == clicked.len()
            && got
                .iter()
                .zip(clicked)
                .all(|(g, c)| near(&g["x"], c[0].as_f64().unwrap()) && near(&g["y"], c[1].as_f64().unwrap()))
    };
    assert!(same_points(&p["added"]["vertices"], &p["clicked"]), "{p}");
    // A path clicked waypoint by waypoint, not looping (the switch turned off).
    let path = &report["drawn_path"];
    assert_eq!(path["mode"]["looping"], false, "{path}");
    assert!(same_points(&path["mode"]["waypoints"], &path["clicked"]), "{path}");
    // Keys held when the page loses focus stop the leader; so does a gamepad let go.
    assert_eq!(report["leader_before_blur"]["mode"], "velocity", "{}", report["leader_before_blur"]);
    assert!(report["leader_before_blur"]["velocity"]["y"].as_f64().unwrap() > 0.0);
    assert_eq!(report["leader_after_blur"]["mode"], "hold", "{}", report["leader_after_blur"]);
    let pad = &report["leader_with_pad"]["velocity"];
    let half = report["max_speed"].as_f64().unwrap() / 2.0;
    assert!(
        (pad["x"].as_f64().unwrap() - half).abs() < 1e-9 && pad["y"].as_f64().unwrap().abs() < 1e-9,
        "the stick half right gave {pad}"
    );
    assert_eq!(report["leader_pad_released"]["mode"], "hold", "{}", report["leader_pad_released"]);
    // The plots scroll on, painted, and the hovered vehicle's error is plotted.
    let plots = &report["plots"];
    assert!(plots["after"]["last_time"].as_f64() > plots["before"]["last_time"].as_f64(), "{plots}");
    assert!(plots["after"]["painted"].as_array().unwrap().iter().all(|n| n.as_u64().unwrap() > 100), "{plots}");
    assert_eq!(plots["after"]["hovered"], plots["hovered_vehicle"], "{plots}");
    // A gain set on one page reaches the session and another page; a bad
    // value shows the server's error and changes nothing.
    assert_eq!(report["k_vl_after"].as_f64(), Some(0.0234));
    assert_eq!(report["k_vl_on_the_other_page"].as_f64(), Some(0.0234));
    assert!(report["k_vl_error"].as_str().unwrap().contains("gains.k_vl"), "{}", report["k_vl_error"]);
    assert_eq!(report["k_vl_kept"].as_f64(), Some(0.0234));
    // The vehicles' push switched on and its range set from the page; a
    // bad range refused with the field named.
    assert_eq!(report["push_after"], true);
    assert_eq!(report["push_on_the_other_page"], true);
    assert_eq!(report["range_after"].as_f64(), Some(1.75));
    assert!(report["range_error"].as_str().unwrap().contains("gains.vehicle_range"), "{}", report["range_error"]);
    assert_eq!(report["range_kept"].as_f64(), Some(1.75));
    // The other page saw the first one's leader command.
    assert!(report["api_leader"].is_object());
    assert_eq!(report["other_page_leader"], report["api_leader"]);
    // Everything the pages sent and received holds to api/ (Ajv, the
    // schemas there), and it was the whole range of what they speak.
    assert_eq!(report["contract_problems"], serde_json::json!([]), "traffic outside the contract in api/");
    let t = &report["traffic"];
    assert!(t["http"].as_u64().unwrap() > 5, "{t}");
    for kind in ["add_obstacle", "move_obstacle", "pause", "remove_obstacle", "resume", "set_leader", "update"] {
        assert!(t["sent"].as_array().unwrap().iter().any(|k| k == kind), "no {kind} sent: {t}");
    }
    for kind in ["ack", "description", "error", "event", "state"] {
        assert!(t["received"].as_array().unwrap().iter().any(|k| k == kind), "no {kind} received: {t}");
    }
    // Loading to the first drawn frame, for the record.
    println!("first frame {} ms after loading", report["first_frame_ms"]);
}

/// With tokens on, the page asks for one and shows what its role allows:
/// a viewer sees no controls (and a click steers nothing), an operator
/// steers but neither creates nor deletes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_shows_what_a_token_allows() {
    const VIEWER: &str = "viewer-token-0123456789";
    const OPERATOR: &str = "operator-token-0123456789";
    let mut cfg = test_config();
    cfg.demo = true;
    cfg.auth = formation_server::config::Auth::new(vec![
        (formation_server::config::Role::Viewer, VIEWER.to_string()),
        (formation_server::config::Role::Operator, OPERATOR.to_string()),
    ])
    .unwrap();
    let srv = TestServer::start(cfg).await;
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/readers/dashboard_auth.cjs");
    let mut cmd = tokio::process::Command::new("node");
    cmd.arg(&script).arg(srv.url("/")).arg(VIEWER).arg(OPERATOR).kill_on_drop(true);
    let out = tokio::time::timeout(Duration::from_secs(120), cmd.output()).await.unwrap().expect("node runs");
    assert!(out.status.success(), "the browser run failed: {}", String::from_utf8_lossy(&out.stderr));
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    println!("{report}");
    assert_eq!(report["page_errors"], serde_json::json!([]));
    let (v, o) = (&report["viewer"], &report["operator"]);
    assert_eq!((v["role"].as_str(), o["role"].as_str()), (Some("viewer"), Some("operator")));
    assert_eq!(v["token_kept"], true);
    // The viewer: no create form, no pause or delete, no steering or settings; its click changed nothing.
    assert_eq!(
        (v["create_form"].as_bool(), v["delete_buttons"].as_u64(), v["pause_buttons"].as_u64()),
        (Some(false), Some(0), Some(0)),
        "{v}"
    );
    assert_eq!((v["steer_visible"].as_bool(), v["settings_visible"].as_bool()), (Some(false), Some(false)), "{v}");
    assert_eq!(v["leader_before"], v["leader_after"], "a viewer's click steered: {v}");
    // The operator: pause, steering and settings, but no create or delete; its click sent the leader.
    assert_eq!((o["create_form"].as_bool(), o["delete_buttons"].as_u64()), (Some(false), Some(0)), "{o}");
    assert!(o["pause_buttons"].as_u64().unwrap() > 0, "{o}");
    assert_eq!((o["steer_visible"].as_bool(), o["settings_visible"].as_bool()), (Some(true), Some(true)), "{o}");
    assert_eq!(o["leader_after"]["mode"], "go_to", "{o}");
    assert_ne!(o["leader_before"], o["leader_after"]);
    // A link carrying the operator's token: let in without asking, the
    // token kept for the tab, and no longer in the address bar.
    let c = &report["carried"];
    assert_eq!(
        (c["role"].as_str(), c["asked"].as_bool(), c["token_kept"].as_str()),
        (Some("operator"), Some(false), Some(OPERATOR)),
        "{c}"
    );
    let address = c["address"].as_str().unwrap();
    assert!(!address.contains(OPERATOR) && address.ends_with("#/"), "{c}");
}

/// A server killed and started again on the same address: the open view
/// says it is reconnecting, reconnects by itself, and draws the new
/// server's session.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_reconnects_to_a_restarted_server() {
    use tokio::io::AsyncBufReadExt;
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let listen = format!("127.0.0.1:{port}");
    let start = |dir: &Path| {
        common::spawn_server_exactly([
            std::ffi::OsStr::new("--listen"),
            listen.as_ref(),
            "--recordings-dir".as_ref(),
            dir.as_os_str(),
        ])
    };
    let (dir_a, dir_b) = (common::temp_dir("reconnect-a"), common::temp_dir("reconnect-b"));
    let mut first = Some(start(&dir_a));
    let base = first.as_ref().unwrap().base.clone();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/readers/dashboard_reconnect.cjs");
    let mut node = tokio::process::Command::new("node")
        .arg(&script)
        .arg(&base)
        .stdout(std::process::Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .expect("node runs");
    let mut lines = tokio::io::BufReader::new(node.stdout.take().unwrap()).lines();
    let mut second = None;
    let mut report = None;
    let run = async {
        while let Some(line) = lines.next_line().await.unwrap() {
            if line == "ready" {
                // kill -9, a moment with nothing there, then a new server.
                let mut s = first.take().unwrap();
                s.process.kill().unwrap();
                s.process.wait().unwrap();
                tokio::time::sleep(Duration::from_millis(1500)).await;
                second = Some(start(&dir_b));
            } else if line.starts_with('{') {
                report = Some(serde_json::from_str::<Value>(&line).unwrap());
            }
        }
    };
    tokio::time::timeout(Duration::from_secs(90), run).await.expect("the browser run finished");
    let status = node.wait().await.unwrap();
    assert!(status.success(), "the browser run failed");
    assert!(second.is_some(), "the view never drew the first server's session");
    let report = report.expect("a report");
    println!("{report}");
    assert_eq!(report["page_errors"], serde_json::json!([]));
    let statuses: Vec<&str> = report["statuses"].as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect();
    assert!(statuses.contains(&"reconnecting"), "the view never said it was reconnecting: {statuses:?}");
    assert_eq!(report["came_back"], true);
    assert_eq!(report["connection"], "live");
}

/// Behind a reverse proxy under a path prefix, and over TLS: the page's
/// URLs are all relative and its WebSocket is `wss:` when the page is
/// `https:`. The proxy (in `dashboard_proxy.cjs`) serves HTTPS at
/// `/formation/` and forwards to this server, itself on TLS.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_works_under_a_path_prefix_and_over_tls() {
    let made = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let dir = common::temp_dir("web-tls");
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert, made.cert.pem()).unwrap();
    std::fs::write(&key, made.key_pair.serialize_pem()).unwrap();
    let mut cfg = test_config();
    cfg.demo = true;
    cfg.tls = Some(formation_server::config::TlsFiles { cert: cert.clone(), key: key.clone() });
    let srv = TestServer::start(cfg).await;
    let server = format!("https://localhost:{}/", srv.addr.port());

    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/readers/dashboard_proxy.cjs");
    let mut cmd = tokio::process::Command::new("node");
    cmd.arg(&script).arg(&server).arg(&cert).arg(&key).kill_on_drop(true);
    let out = tokio::time::timeout(Duration::from_secs(120), cmd.output()).await.unwrap().expect("node runs");
    assert!(out.status.success(), "the browser run failed: {}", String::from_utf8_lossy(&out.stderr));
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    println!("{report}");

    let leader = &report["server_leader"];
    for (name, page, origin) in [
        ("proxied", &report["proxied"], format!("https://localhost:{}/formation/", report["proxy_port"])),
        ("direct", &report["direct"], server.clone()),
    ] {
        assert_eq!(page["errors"], serde_json::json!([]), "{name}: {page}");
        assert_eq!(page["failed"], serde_json::json!([]), "{name}: requests failed: {page}");
        // Every request the page made went under its own base, prefix and all.
        let requests = page["requests"].as_array().unwrap();
        assert!(requests.len() > 5, "{name}: {page}");
        assert!(
            requests.iter().all(|u| u.as_str().unwrap().starts_with(&origin)),
            "{name}: a request left {origin}: {page}"
        );
        assert_eq!(page["sessions"], serde_json::json!([1]), "{name}: {page}");
        // Its stream went over wss:, under the same base.
        let socket = page["socket"].as_str().unwrap();
        assert!(socket.starts_with(&origin.replacen("https:", "wss:", 1)), "{name}: the socket went to {socket}");
        assert!(page["drawn"].as_u64().unwrap() > 0, "{name}: {page}");
        assert_eq!(page["connection"], "live", "{name}: {page}");
        assert!(page["leader"].is_object(), "{name}: the click did not steer: {page}");
    }
    // The last click, seen by the server itself.
    let target = &report["direct"]["leader"];
    assert_eq!(leader["mode"]["target"], *target, "the server's leader: {leader}");
    // The proxy forwarded the stream's upgrade too.
    assert!(
        report["proxy_saw"]
            .as_array()
            .unwrap()
            .iter()
            .any(|u| u.as_str().unwrap().starts_with("/formation/v1/sessions/1/ws")),
        "{}",
        report["proxy_saw"]
    );
}

/// The experiments pages, as an admin uses them: an experiment started
/// from the form and followed to its end, its plot drawn and its grid
/// points listed, and a click on a point opening that setting's first run
/// as a paused session of the same spec.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_runs_an_experiment_and_opens_a_run() {
    let srv = TestServer::start(test_config()).await;
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/readers/dashboard_experiments.cjs");
    let mut cmd = tokio::process::Command::new("node");
    cmd.arg(&script).arg(srv.url("/")).kill_on_drop(true);
    let out = tokio::time::timeout(Duration::from_secs(120), cmd.output()).await.unwrap().expect("node runs");
    assert!(out.status.success(), "the browser run failed: {}", String::from_utf8_lossy(&out.stderr));
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    println!("{report}");
    assert_eq!(report["page_errors"], serde_json::json!([]));
    let id = report["experiment"].as_u64().unwrap();
    let info = srv.get(&format!("/v1/experiments/{id}")).await;
    assert_eq!((info["runs"].as_u64(), info["status"].as_str()), (Some(12), Some("done")), "{info}");
    assert!(report["progress"].as_str().unwrap().starts_with("done: 12 of 12 runs"), "{report}");
    // Three grid points, each over four seeds.
    let groups = report["groups"].as_array().unwrap();
    assert_eq!(groups.len(), 3, "{report}");
    assert!(groups.iter().all(|g| g[1] == "4"), "{report}");
    assert!(report["plot_inked"].as_u64().unwrap() > 500, "{report}");
    assert_eq!(report["listed"][2], "done");
    // The click: the middle setting's first run, as a paused session whose
    // gain is that setting.
    let k_vl = report["clicked"]["params.gains.k_vl"].as_f64().unwrap();
    assert!((k_vl - 0.03).abs() < 1e-12, "{report}");
    let session = srv.get(&format!("/v1/sessions/{}", report["session"])).await;
    assert_eq!(session["status"], "paused", "{session}");
    assert_eq!(session["name"], format!("experiment {id}, run 4"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboards_timeline_shows_the_past_forks_and_seeks() {
    let srv = TestServer::start(test_config()).await;
    let id = srv.create(serde_json::json!({ "preset": "paper-fig10-passage", "paused": true, "record": false })).await;
    let (status, _) =
        srv.call("POST", &format!("/v1/sessions/{id}/advance"), Some(serde_json::json!({ "steps": 300 }))).await;
    assert_eq!(status, 200);
    let by = serde_json::json!({ "by": { "x": 0.0, "y": 2.0 } });
    assert_eq!(srv.call("POST", &format!("/v1/sessions/{id}/obstacles/1/move"), Some(by)).await.0, 200);
    assert_eq!(
        srv.call("POST", &format!("/v1/sessions/{id}/advance"), Some(serde_json::json!({ "steps": 300 }))).await.0,
        200
    );

    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/readers/dashboard_history.cjs");
    let mut cmd = tokio::process::Command::new("node");
    cmd.arg(&script).arg(srv.url("/")).arg(id.to_string()).arg("150").kill_on_drop(true);
    let out = tokio::time::timeout(Duration::from_secs(120), cmd.output())
        .await
        .expect("within 2 minutes")
        .expect("node runs");
    assert!(out.status.success(), "the browser run failed: {}", String::from_utf8_lossy(&out.stderr));
    let report: Value =
        serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)));
    println!("{report}");
    assert_eq!(report["page_errors"], serde_json::json!([]));
    // The timeline spans the history, the move marked on it.
    assert_eq!(report["slider"], serde_json::json!({ "min": 0, "max": 600, "value": 600 }));
    assert_eq!(report["marks"], serde_json::json!(["tick 301: obstacle moved"]));
    // Tick 150 drawn as the server has it, with obstacle 1 where it was then.
    let past = srv.get(&format!("/v1/sessions/{id}/state?tick=150&obstacles=true")).await;
    let drawn = report["drawn"]["vehicles"].as_array().unwrap();
    let vehicles = past["vehicles"].as_array().unwrap();
    assert_eq!(drawn.len(), vehicles.len());
    for (d, v) in drawn.iter().zip(vehicles) {
        assert_eq!((d[0].as_f64(), d[1].as_f64()), (v["x"].as_f64(), v["y"].as_f64()));
    }
    // (Compared as numbers: the page writes 0.0 as 0.)
    let centre_y = |o: &Value| o[0]["center"]["y"].as_f64();
    assert_eq!(report["drawn"]["obstacles"].as_array().map(Vec::len), past["obstacles"].as_array().map(Vec::len));
    assert_eq!(centre_y(&report["drawn"]["obstacles"]), Some(-19.5), "obstacle 1 before its move");
    assert_eq!(centre_y(&report["drawn"]["obstacles"]), centre_y(&past["obstacles"]));
    // Resumed from there: the session is back at tick 150.
    assert_eq!(report["after_seek"], "live");
    // The fork, from tick 75, opened in a tab of its own.
    let sessions = srv.get("/v1/sessions").await;
    let fork = sessions.as_array().unwrap().iter().find(|s| s["id"] != id).expect("a fork was made").clone();
    assert_eq!(fork["fork"], serde_json::json!({ "parent": id, "tick": 75 }));
    let tab = report["fork_tab"].as_str().unwrap_or("");
    assert!(tab.ends_with(&format!("#/sessions/{}/compare/{id}", fork["id"])), "{}", report["fork_tab"]);
    // There, the original's vehicles as ghosts over the fork's, where the server has them.
    let ghosts = &report["ghosts"];
    assert_eq!(ghosts["session"], id, "{ghosts}");
    assert_eq!(ghosts["own"], 12, "{ghosts}");
    let original = srv.get(&format!("/v1/sessions/{id}/state?tick={}", ghosts["tick"])).await;
    let drawn = ghosts["vehicles"].as_array().unwrap();
    assert_eq!(drawn.len(), 12);
    for (d, v) in drawn.iter().zip(original["vehicles"].as_array().unwrap()) {
        assert_eq!((d[0].as_f64(), d[1].as_f64()), (v["x"].as_f64(), v["y"].as_f64()));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_switches_the_models_draws_the_links_and_fails_a_vehicle() {
    let srv = TestServer::start(test_config()).await;
    let id = srv.create(serde_json::json!({ "preset": "paper-fig8b-triangle", "rate_hz": 20, "record": false })).await;
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/readers/dashboard_models.cjs");
    let mut cmd = tokio::process::Command::new("node");
    cmd.arg(&script).arg(srv.url("/")).arg(id.to_string()).kill_on_drop(true);
    let out = tokio::time::timeout(Duration::from_secs(120), cmd.output())
        .await
        .expect("within 2 minutes")
        .expect("node runs");
    assert!(out.status.success(), "the browser run failed: {}", String::from_utf8_lossy(&out.stderr));
    let report: Value =
        serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)));
    println!("{report}");
    assert_eq!(report["page_errors"], serde_json::json!([]));
    assert_eq!(report["before"]["links_switch"], false);
    assert_eq!(report["before"]["loss_disabled"], true);
    assert!(report["before"]["drawn_links"].is_null(), "without the model the plain links: {report}");
    assert!(report["drawn_lost"]["lost"].as_u64().unwrap() > 0, "{report}");
    assert_eq!(report["loss_shown"], serde_json::json!({ "value": 0.6, "disabled": false, "text": "0.6" }));
    assert_eq!(report["silent"]["status"], "silent");
    assert!(report["refused"].as_str().unwrap().starts_with("vehicle"), "{report}");
    assert_eq!(
        report["after_off"],
        serde_json::json!({ "links_switch": false, "loss_disabled": true, "lost": 0, "down": true })
    );
    // What the page did is the session's, as the API sees it.
    let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws")).await;
    let d = ws.next_of("description", Duration::from_secs(5)).await.unwrap();
    assert!(d["models"]["comm"].is_null(), "{d}");
    assert!(d["models"]["actuation"]["max_wheel_speed"].as_f64().unwrap() > 0.0, "{d}");
    assert_eq!(d["models"]["failing"], serde_json::json!([{ "vehicle": 1, "failure": "silent" }]));
}
