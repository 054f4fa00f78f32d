//! Idle connections and slowloris clients cannot lock
//! everyone out. Attackers connect from 127.0.0.2 (a loopback address of
//! their own), the normal client from 127.0.0.1.

mod common;

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use common::*;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpSocket, TcpStream};

async fn connect_from(local: &str, to: SocketAddr) -> std::io::Result<TcpStream> {
    let s = TcpSocket::new_v4()?;
    s.bind(format!("{local}:0").parse().unwrap())?;
    s.connect(to).await
}

/// Whether the server closed `s` within `within` (a read that ends).
async fn closed_within(s: &mut TcpStream, within: Duration) -> bool {
    let mut buf = [0u8; 4096];
    let deadline = tokio::time::Instant::now() + within;
    loop {
        match tokio::time::timeout_at(deadline, s.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => return true,
            Ok(Ok(_)) => continue,
            Err(_) => return false,
        }
    }
}

fn limited(max_total: usize, max_per_address: usize, header_read_timeout: Duration) -> formation_server::Config {
    let mut cfg = test_config();
    cfg.connections.max_total = max_total;
    cfg.connections.max_per_address = max_per_address;
    cfg.connections.header_read_timeout = header_read_timeout;
    cfg
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_address_cannot_take_every_connection() {
    let mut srv = TestServer::start(limited(1000, 20, Duration::from_secs(30))).await;
    // The attacker's first 20 are held open; the rest are closed at once.
    let mut held = Vec::new();
    for _ in 0..20 {
        held.push(connect_from("127.0.0.2", srv.addr).await.unwrap());
    }
    let mut extra = connect_from("127.0.0.2", srv.addr).await.unwrap();
    assert!(closed_within(&mut extra, Duration::from_secs(2)).await, "the 21st connection from one address is closed");
    assert!(!closed_within(&mut held[0], Duration::from_millis(300)).await, "the first 20 are kept");
    // Everyone else is served.
    let r = srv.http.get(srv.url("/healthz")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let metrics = srv.http.get(srv.url("/metrics")).send().await.unwrap().text().await.unwrap();
    let refused: f64 = metrics
        .lines()
        .find_map(|l| l.strip_prefix("formation_connections_refused_total "))
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    assert!(refused >= 1.0, "{refused}");
    // A place given back is free again.
    drop(held.pop());
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut again = connect_from("127.0.0.2", srv.addr).await.unwrap();
    assert!(!closed_within(&mut again, Duration::from_millis(300)).await);
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_and_slowloris_connections_are_closed_at_the_header_timeout() {
    let timeout = Duration::from_secs(1);
    let mut srv = TestServer::start(limited(1000, 1000, timeout)).await;
    // Idle: connects and sends nothing.
    let mut idle = connect_from("127.0.0.2", srv.addr).await.unwrap();
    // Slowloris: a header line now and then, never the end of the headers.
    let mut slow = connect_from("127.0.0.2", srv.addr).await.unwrap();
    let t = Instant::now();
    slow.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n").await.unwrap();
    let writer = tokio::spawn(async move {
        for i in 0..20 {
            tokio::time::sleep(Duration::from_millis(200)).await;
            if slow.write_all(format!("X-Slow-{i}: a\r\n").as_bytes()).await.is_err() {
                return (slow, true);
            }
        }
        (slow, false)
    });
    assert!(closed_within(&mut idle, Duration::from_secs(5)).await, "an idle connection is closed");
    let (mut slow, _) = writer.await.unwrap();
    assert!(closed_within(&mut slow, Duration::from_secs(5)).await, "a slowloris connection is closed");
    assert!(t.elapsed() < Duration::from_secs(6));
    // A keep-alive connection that goes idle after a request is closed too.
    let mut kept = connect_from("127.0.0.1", srv.addr).await.unwrap();
    kept.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n").await.unwrap();
    let mut buf = [0u8; 64];
    let n = kept.read(&mut buf).await.unwrap();
    assert!(buf[..n].starts_with(b"HTTP/1.1 200"), "{}", String::from_utf8_lossy(&buf[..n]));
    assert!(closed_within(&mut kept, Duration::from_secs(5)).await, "an idle keep-alive connection is closed");
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_normal_client_is_served_through_a_flood_of_idle_and_slow_connections() {
    let mut srv = TestServer::start(limited(4000, 512, Duration::from_secs(2))).await;
    let id = srv.create(diamond(10.0)).await;
    // 2,000 idle connections and 200 slowloris ones from the attacker.
    let mut flood = Vec::new();
    for _ in 0..2000 {
        if let Ok(s) = connect_from("127.0.0.2", srv.addr).await {
            flood.push(s);
        }
    }
    for _ in 0..200 {
        if let Ok(mut s) = connect_from("127.0.0.2", srv.addr).await {
            let _ = s.write_all(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n").await;
            flood.push(s);
        }
    }
    // The normal client: requests, a WebSocket, a command.
    for _ in 0..20 {
        let r = srv.http.get(srv.url(&format!("/v1/sessions/{id}/state"))).send().await.unwrap();
        assert_eq!(r.status().as_u16(), 200);
    }
    let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws")).await;
    assert_eq!(ws.next_json(Duration::from_secs(5)).await.unwrap()["type"], "description");
    let (s, v) =
        srv.call("PUT", &format!("/v1/sessions/{id}/leader"), Some(serde_json::json!({ "mode": "hold" }))).await;
    assert_eq!(s, 200, "{v}");
    drop(flood);
    srv.stop().await;
}

/// Idle connections from twenty
/// addresses fill every place, and still a normal client is served (the
/// oldest idle connection makes room), while a WebSocket viewer, which is
/// in use, keeps its connection.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_from_many_addresses_cannot_fill_every_place() {
    let mut srv = TestServer::start(limited(300, 50, Duration::from_secs(30))).await;
    let id = srv.create(diamond(10.0)).await;
    let mut viewer = srv.ws(&format!("/v1/sessions/{id}/ws")).await;
    assert_eq!(viewer.next_json(Duration::from_secs(5)).await.unwrap()["type"], "description");
    let mut flood = Vec::new();
    for i in 0..400 {
        if let Ok(s) = connect_from(&format!("127.0.3.{}", 1 + i / 20), srv.addr).await {
            flood.push(s);
        }
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    // Every place is taken (300), but the normal client gets one each time.
    for _ in 0..20 {
        let r = srv.http.get(srv.url(&format!("/v1/sessions/{id}/state"))).send().await.unwrap();
        assert_eq!(r.status().as_u16(), 200);
    }
    let metrics = srv.http.get(srv.url("/metrics")).send().await.unwrap().text().await.unwrap();
    let evicted: f64 = metrics
        .lines()
        .find_map(|l| l.strip_prefix("formation_connections_evicted_total "))
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    assert!(evicted >= 100.0, "{evicted} idle connections were closed for newer ones");
    // The oldest idle ones were closed; the newest are still open.
    assert!(closed_within(&mut flood[0], Duration::from_secs(2)).await, "the oldest idle connection made room");
    let last = flood.len() - 1;
    assert!(!closed_within(&mut flood[last], Duration::from_millis(200)).await, "the newest idle connection is kept");
    // The viewer, in use all along, still streams.
    let mut states = 0;
    while states < 3 {
        let m = viewer.next_json(Duration::from_secs(5)).await.expect("the viewer's connection is kept");
        states += (m["type"] == "state") as u32;
    }
    drop(flood);
    srv.stop().await;
}

/// CPU seconds a process has used (Linux).
fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    let fields: Vec<&str> = stat.rsplit_once(')').unwrap().1.split_whitespace().collect();
    let ticks = formation_server::os::clock_ticks_per_second();
    (fields[11].parse::<f64>().unwrap() + fields[12].parse::<f64>().unwrap()) / ticks
}

/// Out of file descriptors, the accept loop backs off
/// instead of spinning on the error, and serves again once descriptors
/// are given back. The real binary, with a limit of 64 descriptors it
/// cannot raise.
#[test]
fn out_of_descriptors_the_server_backs_off_and_recovers() {
    let dir = temp_dir("descriptors");
    // The shell lowers the limit, soft and hard, then becomes the server.
    let mut command = std::process::Command::new("sh");
    command
        .args(["-c", "ulimit -n 64 && exec \"$0\" \"$@\"", env!("CARGO_BIN_EXE_formation-server")])
        .args(["--listen", "127.0.0.1:0", "--no-demo", "true", "--header-read-timeout", "2", "--recordings-dir"])
        .arg(&dir);
    let srv = spawn_command(command);
    let addr: SocketAddr = srv.base.trim_start_matches("http://").parse().unwrap();
    let pid = srv.process.id();
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        // Far more idle connections than the server has descriptors.
        let mut idle = Vec::new();
        for _ in 0..150 {
            if let Ok(s) = connect_from("127.0.0.2", addr).await {
                idle.push(s);
            }
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
        let before = cpu_seconds(pid);
        tokio::time::sleep(Duration::from_secs(1)).await;
        let used = cpu_seconds(pid) - before;
        assert!(used < 0.5, "the server used {used} s of CPU in a second out of descriptors: it spins");
        // The idle clients go away, giving the descriptors back; then a
        // normal client is served.
        drop(idle);
        let http = reqwest::Client::new();
        let deadline = Instant::now() + Duration::from_secs(15);
        let metrics = loop {
            match http.get(format!("{}/metrics", srv.base)).timeout(Duration::from_secs(2)).send().await {
                Ok(r) if r.status() == 200 => break r.text().await.unwrap(),
                _ => assert!(Instant::now() < deadline, "the server never served again"),
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        };
        let errors: f64 = metrics
            .lines()
            .find_map(|l| l.strip_prefix("formation_accept_errors_total "))
            .unwrap()
            .trim()
            .parse()
            .unwrap();
        assert!(errors >= 1.0, "no accept failed: the test did not run out of descriptors");
        assert!(errors < 100.0, "{errors} failed accepts: the loop did not back off");
    });
}
