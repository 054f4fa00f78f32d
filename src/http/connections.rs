//! The accept loop: every connection counted against a total and a
//! per-address cap, every request's headers (and every idle keep-alive
//! connection's next request) given a deadline, accept errors backed off
//! rather than spun on, and a graceful end.
//!
//! A connection over a cap is closed at once, before anything is read; a
//! client that opens a connection and sends nothing, or sends headers a
//! byte at a time (slowloris), is closed at the header-read timeout. Upgraded
//! WebSockets are left to their own pings and stall timeout.

use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::extract::ConnectInfo;
use axum::Router;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto::Builder;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tower::ServiceExt;

use crate::config::{ConnectionLimits, TlsFiles};
use tokio_rustls::rustls;
use crate::telemetry::Telemetry;

#[derive(Default)]
struct Counts {
    total: AtomicUsize,
    /// A std mutex, held only to count.
    per_address: Mutex<HashMap<IpAddr, usize>>,
}

/// A connection's place in the counts, given back when it ends.
struct Place {
    counts: Arc<Counts>,
    address: IpAddr,
}

impl Counts {
    fn take(self: &Arc<Self>, address: IpAddr, limits: &ConnectionLimits) -> Option<Place> {
        if self.total.fetch_add(1, Ordering::AcqRel) >= limits.max_total {
            self.total.fetch_sub(1, Ordering::AcqRel);
            return None;
        }
        let mut per = self.per_address.lock().expect("the connection counts are never poisoned");
        let n = per.entry(address).or_insert(0);
        if *n >= limits.max_per_address {
            drop(per);
            self.total.fetch_sub(1, Ordering::AcqRel);
            return None;
        }
        *n += 1;
        Some(Place { counts: self.clone(), address })
    }
}

impl Drop for Place {
    fn drop(&mut self) {
        self.counts.total.fetch_sub(1, Ordering::AcqRel);
        let mut per = self.counts.per_address.lock().expect("the connection counts are never poisoned");
        if let Some(n) = per.get_mut(&self.address) {
            *n -= 1;
            if *n == 0 {
                per.remove(&self.address);
            }
        }
    }
}

/// The TLS side of the server, from its PEM files: the chain, and the
/// key (PKCS#8, PKCS#1 or SEC1).
pub fn tls_config(files: &TlsFiles) -> Result<Arc<rustls::ServerConfig>, String> {
    use rustls_pki_types::pem::PemObject;
    use rustls_pki_types::{CertificateDer, PrivateKeyDer};
    let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(&files.cert)
        .and_then(|it| it.collect::<Result<_, _>>())
        .map_err(|e| format!("--tls-cert {}: {e}", files.cert.display()))?;
    if certs.is_empty() {
        return Err(format!("--tls-cert {}: no certificate in it", files.cert.display()));
    }
    let key = PrivateKeyDer::from_pem_file(&files.key).map_err(|e| format!("--tls-key {}: {e}", files.key.display()))?;
    // ring, so that the build needs no cmake (aws-lc-rs would); rustls
    // marks it deprecated for its lack of post-quantum key exchange.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let mut config = rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| format!("TLS: {e}"))?
        .with_no_client_auth()
        .with_single_cert(certs, key)
        .map_err(|e| format!("--tls-cert and --tls-key: {e}"))?;
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(Arc::new(config))
}

/// Serves `app` on `listener` until `token` is cancelled; then stops
/// accepting and returns once every plain connection has finished its
/// request (the caller bounds how long that may take). With `tls`, every
/// connection is TLS first; its handshake has the header-read timeout.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    limits: ConnectionLimits,
    token: CancellationToken,
    telemetry: Arc<Telemetry>,
    tls: Option<Arc<rustls::ServerConfig>>,
) {
    let acceptor = tls.map(tokio_rustls::TlsAcceptor::from);
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    let counts = Arc::new(Counts::default());
    let mut builder = Builder::new(TokioExecutor::new());
    builder.http1().timer(TokioTimer::new()).header_read_timeout(limits.header_read_timeout);
    let mut backoff = Duration::from_millis(5);
    loop {
        let (tcp, peer): (tokio::net::TcpStream, SocketAddr) = tokio::select! {
            r = listener.accept() => match r {
                Ok(c) => {
                    backoff = Duration::from_millis(5);
                    c
                }
                Err(e) => {
                    // Out of descriptors, most often: wait for some to be
                    // given back rather than spin on the error.
                    tracing::warn!(error = %e, backoff_ms = backoff.as_millis() as u64, "accept failed");
                    telemetry.accept_errors.inc();
                    tokio::select! {
                        _ = tokio::time::sleep(backoff) => {}
                        _ = token.cancelled() => break,
                    }
                    backoff = (backoff * 2).min(Duration::from_secs(1));
                    continue;
                }
            },
            _ = token.cancelled() => break,
        };
        let Some(place) = counts.take(peer.ip(), &limits) else {
            telemetry.connections_refused.inc();
            drop(tcp);
            continue;
        };
        telemetry.connections_accepted.inc();
        // Frames and acks are small writes that must go out at once; Nagle's
        // algorithm with delayed ACKs would hold them for 40 ms.
        let _ = tcp.set_nodelay(true);
        let app = app.clone();
        let service = hyper::service::service_fn(move |mut req: hyper::Request<hyper::body::Incoming>| {
            req.extensions_mut().insert(ConnectInfo(peer));
            app.clone().oneshot(req)
        });
        match &acceptor {
            None => {
                let conn = graceful.watch(builder.serve_connection_with_upgrades(TokioIo::new(tcp), service).into_owned());
                tokio::spawn(async move {
                    let _place = place;
                    if let Err(e) = conn.await {
                        tracing::debug!(error = %e, "connection ended with an error");
                    }
                });
            }
            Some(acceptor) => {
                // The handshake happens on the connection's own task; the
                // graceful watch starts once it is done.
                let (acceptor, builder, watcher) = (acceptor.clone(), builder.clone(), graceful.watcher());
                let timeout = limits.header_read_timeout;
                tokio::spawn(async move {
                    let _place = place;
                    let stream = match tokio::time::timeout(timeout, acceptor.accept(tcp)).await {
                        Ok(Ok(s)) => s,
                        Ok(Err(e)) => return tracing::debug!(error = %e, "TLS handshake failed"),
                        Err(_) => return tracing::debug!("TLS handshake timed out"),
                    };
                    let conn = watcher.watch(builder.serve_connection_with_upgrades(TokioIo::new(stream), service).into_owned());
                    if let Err(e) = conn.await {
                        tracing::debug!(error = %e, "connection ended with an error");
                    }
                });
            }
        }
    }
    drop(listener);
    graceful.shutdown().await;
}
