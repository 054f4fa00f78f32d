//! TLS: HTTPS and WSS with a certificate this test makes, over
//! real sockets, checked by a client that trusts only that certificate.

mod common;

use std::sync::Arc;
use std::time::Duration;

use common::*;
use futures_util::StreamExt;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_rustls::rustls;

struct Certificate {
    connector: tokio_rustls::TlsConnector,
    files: formation_server::config::TlsFiles,
}

fn certificate() -> Certificate {
    let made = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let dir = temp_dir("tls");
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert, made.cert.pem()).unwrap();
    std::fs::write(&key, made.key_pair.serialize_pem()).unwrap();
    let mut roots = rustls::RootCertStore::empty();
    roots.add(made.cert.der().clone()).unwrap();
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots)
        .with_no_client_auth();
    Certificate {
        connector: tokio_rustls::TlsConnector::from(Arc::new(config)),
        files: formation_server::config::TlsFiles { cert, key },
    }
}

async fn tls_connect(srv: &TestServer, c: &Certificate) -> tokio_rustls::client::TlsStream<tokio::net::TcpStream> {
    let tcp = tokio::net::TcpStream::connect(srv.addr).await.unwrap();
    let name = rustls::pki_types::ServerName::try_from("localhost").unwrap();
    c.connector.connect(name, tcp).await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn https_and_wss_with_a_certificate() {
    let c = certificate();
    let mut cfg = test_config();
    cfg.tls = Some(c.files.clone());
    let mut srv = TestServer::start(cfg).await;

    // HTTPS.
    let mut s = tls_connect(&srv, &c).await;
    let body = r#"{"preset":"paper-fig6-diamond"}"#;
    let req = format!(
        "POST /v1/sessions HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    s.write_all(req.as_bytes()).await.unwrap();
    let mut out = vec![0u8; 4096];
    let n = tokio::time::timeout(Duration::from_secs(5), s.read(&mut out)).await.expect("an answer in time").unwrap();
    let out = String::from_utf8_lossy(&out[..n]).to_string();
    assert!(out.starts_with("HTTP/1.1 201"), "{out}");

    // WSS: our WebSocket, through the TLS stream.
    let s = tls_connect(&srv, &c).await;
    let (mut ws, _) = tokio::time::timeout(
        Duration::from_secs(5),
        tokio_tungstenite::client_async("wss://localhost/v1/sessions/1/ws", s),
    )
    .await
    .expect("a handshake in time")
    .unwrap();
    let first = tokio::time::timeout(Duration::from_secs(5), ws.next()).await.unwrap().unwrap().unwrap();
    let v: serde_json::Value = serde_json::from_str(first.to_text().unwrap()).unwrap();
    assert_eq!(v["type"], "description");

    // Plain HTTP on the TLS port gets no HTTP answer.
    let mut plain = tokio::net::TcpStream::connect(srv.addr).await.unwrap();
    plain.write_all(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\n\r\n").await.unwrap();
    let mut buf = Vec::new();
    let _ = tokio::time::timeout(Duration::from_secs(3), plain.read_to_end(&mut buf)).await;
    assert!(!buf.starts_with(b"HTTP/1.1 200"), "{}", String::from_utf8_lossy(&buf));
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_certificate_files_are_refused_at_start() {
    let dir = temp_dir("tls-bad");
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert, "not a certificate").unwrap();
    std::fs::write(&key, "not a key").unwrap();
    let mut cfg = test_config();
    cfg.tls = Some(formation_server::config::TlsFiles { cert, key });
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let err = formation_server::start(listener, cfg).await.err().expect("refused");
    assert!(err.to_string().contains("--tls-cert"), "{err}");
}

/// The container's health probe (`formation-server healthcheck`) with no
/// `--url` reads the server's settings from the environment, as the
/// server does, and so asks a TLS server over TLS on its port; told to
/// speak plain HTTP to it, it fails and says why.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_health_probe_follows_the_servers_tls_and_port() {
    let c = certificate();
    let mut cfg = test_config();
    cfg.tls = Some(c.files.clone());
    let mut srv = TestServer::start(cfg).await;
    let probe = |args: &[&str], env: Vec<(&str, std::path::PathBuf)>| {
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_formation-server"));
        cmd.arg("healthcheck").args(args);
        for (k, v) in env {
            cmd.env(k, v);
        }
        cmd.output().unwrap()
    };
    let settings = vec![
        ("FORMATION_LISTEN", srv.addr.to_string().into()),
        ("FORMATION_TLS_CERT", c.files.cert.clone()),
        ("FORMATION_TLS_KEY", c.files.key.clone()),
    ];
    let out = tokio::task::spawn_blocking(move || probe(&[], settings)).await.unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let https = format!("https://{}", srv.addr);
    let plain = format!("http://{}", srv.addr);
    let (ok, bad) = tokio::task::spawn_blocking(move || {
        (probe(&["--url", &https], vec![]), probe(&["--url", &plain, "--timeout", "2"], vec![]))
    })
    .await
    .unwrap();
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    assert!(!bad.status.success());
    let said = String::from_utf8_lossy(&bad.stderr);
    assert!(said.contains("/healthz"), "{said}");
    srv.stop().await;
}
