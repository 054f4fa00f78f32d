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

use crate::config::ConnectionLimits;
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

/// Serves `app` on `listener` until `token` is cancelled; then stops
/// accepting and returns once every plain connection has finished its
/// request (the caller bounds how long that may take).
pub async fn serve(listener: TcpListener, app: Router, limits: ConnectionLimits, token: CancellationToken, telemetry: Arc<Telemetry>) {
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
        let conn = builder.serve_connection_with_upgrades(TokioIo::new(tcp), service).into_owned();
        let conn = graceful.watch(conn);
        tokio::spawn(async move {
            let _place = place;
            if let Err(e) = conn.await {
                tracing::debug!(error = %e, "connection ended with an error");
            }
        });
    }
    drop(listener);
    graceful.shutdown().await;
}
