//! The accept loop: every connection counted against a total and a
//! per-address cap, every request's headers (and every idle keep-alive
//! connection's next request) given a deadline, accept errors backed off
//! rather than spun on, and a graceful end.
//!
//! A connection over its address's cap is closed at once, before anything
//! is read. When every place is taken, the oldest connection that has not
//! sent a request yet is closed to make room for the new one (a flood of
//! idle connections from many addresses cannot keep a real client out);
//! only when every connection is in use is the new one closed. A client
//! that opens a connection and sends nothing, or sends headers a byte at a
//! time (slowloris), is closed at the header-read timeout. Upgraded
//! WebSockets are left to their own pings and stall timeout.

use std::collections::{BTreeMap, HashMap};
use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::{AtomicU64, Ordering};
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
use crate::telemetry::Telemetry;
use tokio_rustls::rustls;

/// Every open connection, by address and by age, with what it has done.
#[derive(Default)]
struct Counts {
    /// A std mutex, held only to count and to choose.
    table: Mutex<Table>,
}

#[derive(Default)]
struct Table {
    next_id: u64,
    per_address: HashMap<IpAddr, usize>,
    /// By id, which is by age.
    open: BTreeMap<u64, (IpAddr, Arc<Activity>)>,
}

/// What a connection has done, and how to close it.
#[derive(Default)]
struct Activity {
    /// Requests whose headers arrived whole.
    requests: AtomicU64,
    /// Cancelled to close the connection for a newer one.
    evict: CancellationToken,
}

/// A connection's place in the counts, given back when it ends.
struct Place {
    counts: Arc<Counts>,
    id: u64,
    activity: Arc<Activity>,
}

/// Why a connection was not given a place.
enum Refused {
    PerAddress,
    Total,
}

impl Table {
    fn release(&mut self, id: u64) {
        if let Some((address, _)) = self.open.remove(&id) {
            if let Some(n) = self.per_address.get_mut(&address) {
                *n -= 1;
                if *n == 0 {
                    self.per_address.remove(&address);
                }
            }
        }
    }
}

impl Counts {
    /// A place for a connection from `address`. When every place is taken,
    /// the oldest connection that has not yet sent a request (an idle or
    /// slowloris one) is closed to make room, so that a flood of them
    /// from many addresses cannot keep a real client out; only when every
    /// open connection is in use is the new one refused.
    fn take(self: &Arc<Self>, address: IpAddr, limits: &ConnectionLimits) -> Result<(Place, bool), Refused> {
        let mut t = self.table.lock().expect("the connection counts are never poisoned");
        if t.per_address.get(&address).copied().unwrap_or(0) >= limits.max_per_address {
            return Err(Refused::PerAddress);
        }
        let mut evicted = false;
        if t.open.len() >= limits.max_total {
            let idle = t
                .open
                .iter()
                .find(|(_, (_, a))| a.requests.load(Ordering::Acquire) == 0)
                .map(|(id, (_, a))| (*id, a.clone()));
            let Some((id, activity)) = idle else { return Err(Refused::Total) };
            activity.evict.cancel();
            t.release(id);
            evicted = true;
        }
        let id = t.next_id;
        t.next_id += 1;
        *t.per_address.entry(address).or_insert(0) += 1;
        let activity = Arc::new(Activity::default());
        t.open.insert(id, (address, activity.clone()));
        Ok((Place { counts: self.clone(), id, activity }, evicted))
    }
}

impl Drop for Place {
    fn drop(&mut self) {
        // An evicted connection's place was given back when it was chosen.
        self.counts.table.lock().expect("the connection counts are never poisoned").release(self.id);
    }
}

/// Why the server's TLS could not be set up; each names the file or flag.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// The certificate chain could not be read.
    #[error("--tls-cert {path}: {source}")]
    Cert { path: String, source: rustls_pki_types::pem::Error },
    /// The file holds no certificate.
    #[error("--tls-cert {0}: no certificate in it")]
    NoCert(String),
    /// The key could not be read.
    #[error("--tls-key {path}: {source}")]
    Key { path: String, source: rustls_pki_types::pem::Error },
    /// rustls refused the protocol versions, or the pair.
    #[error("{what}: {source}")]
    Rustls { what: &'static str, source: rustls::Error },
}

/// The TLS side of the server, from its PEM files: the chain, and the
/// key (PKCS#8, PKCS#1 or SEC1).
///
/// # Errors
///
/// A file that cannot be read or holds nothing usable, or a key that is
/// not the certificate's.
pub fn tls_config(files: &TlsFiles) -> Result<Arc<rustls::ServerConfig>, TlsError> {
    use rustls_pki_types::pem::PemObject;
    use rustls_pki_types::{CertificateDer, PrivateKeyDer};
    let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(&files.cert)
        .and_then(|it| it.collect::<Result<_, _>>())
        .map_err(|source| TlsError::Cert { path: files.cert.display().to_string(), source })?;
    if certs.is_empty() {
        return Err(TlsError::NoCert(files.cert.display().to_string()));
    }
    let key = PrivateKeyDer::from_pem_file(&files.key)
        .map_err(|source| TlsError::Key { path: files.key.display().to_string(), source })?;
    // ring, so that the build needs no cmake (aws-lc-rs would); rustls
    // marks it deprecated for its lack of post-quantum key exchange.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let mut config = rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|source| TlsError::Rustls { what: "TLS", source })?
        .with_no_client_auth()
        .with_single_cert(certs, key)
        .map_err(|source| TlsError::Rustls { what: "--tls-cert and --tls-key", source })?;
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(Arc::new(config))
}

/// Connections the kernel may hold for us while we are busy accepting
/// (capped by `net.core.somaxconn`): a burst of thousands of connects then
/// waits in the queue instead of having its SYNs dropped and retried a
/// second later, which would also delay the normal clients among them.
pub const LISTEN_BACKLOG: u32 = 8192;

/// Binds `addr` with [`LISTEN_BACKLOG`] (the standard library's bind
/// asks for 128, tokio's for 1,024).
pub fn listen(addr: SocketAddr) -> std::io::Result<TcpListener> {
    let socket = if addr.is_ipv4() { tokio::net::TcpSocket::new_v4()? } else { tokio::net::TcpSocket::new_v6()? };
    socket.set_reuseaddr(true)?;
    socket.bind(addr)?;
    socket.listen(LISTEN_BACKLOG)
}

/// The next connection, or `None` once `token` is cancelled. A failed
/// accept (out of descriptors, most often) waits for some to be given
/// back, `backoff` doubling up to a second, rather than spin on the error.
async fn accept(
    listener: &TcpListener,
    backoff: &mut Duration,
    token: &CancellationToken,
    telemetry: &Telemetry,
) -> Option<(tokio::net::TcpStream, SocketAddr)> {
    loop {
        tokio::select! {
            r = listener.accept() => match r {
                Ok(c) => {
                    *backoff = Duration::from_millis(5);
                    return Some(c);
                }
                Err(e) => {
                    tracing::warn!(error = %e, backoff_ms = backoff.as_millis() as u64, "accept failed");
                    telemetry.accept_errors.inc();
                    tokio::select! {
                        _ = tokio::time::sleep(*backoff) => {}
                        _ = token.cancelled() => return None,
                    }
                    *backoff = (*backoff * 2).min(Duration::from_secs(1));
                }
            },
            _ = token.cancelled() => return None,
        }
    }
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
        let Some((tcp, peer)) = accept(&listener, &mut backoff, &token, &telemetry).await else {
            break;
        };
        let place = match counts.take(peer.ip(), &limits) {
            Ok((place, evicted)) => {
                if evicted {
                    telemetry.connections_evicted.inc();
                }
                place
            }
            Err(Refused::PerAddress | Refused::Total) => {
                telemetry.connections_refused.inc();
                drop(tcp);
                continue;
            }
        };
        telemetry.connections_accepted.inc();
        // Frames and acks are small writes that must go out at once; Nagle's
        // algorithm with delayed ACKs would hold them for 40 ms.
        let _ = tcp.set_nodelay(true);
        let app = app.clone();
        let activity = place.activity.clone();
        let service = hyper::service::service_fn(move |mut req: hyper::Request<hyper::body::Incoming>| {
            activity.requests.fetch_add(1, Ordering::AcqRel);
            req.extensions_mut().insert(ConnectInfo(peer));
            app.clone().oneshot(req)
        });
        let evict = place.activity.evict.clone();
        match &acceptor {
            None => {
                let conn =
                    graceful.watch(builder.serve_connection_with_upgrades(TokioIo::new(tcp), service).into_owned());
                tokio::spawn(async move {
                    let _place = place;
                    tokio::select! {
                        r = conn => if let Err(e) = r {
                            tracing::debug!(error = %e, "connection ended with an error");
                        },
                        // Dropping the connection closes it.
                        _ = evict.cancelled() => {}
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
                    let stream = tokio::select! {
                        r = tokio::time::timeout(timeout, acceptor.accept(tcp)) => match r {
                            Ok(Ok(s)) => s,
                            Ok(Err(e)) => return tracing::debug!(error = %e, "TLS handshake failed"),
                            Err(_) => return tracing::debug!("TLS handshake timed out"),
                        },
                        _ = evict.cancelled() => return,
                    };
                    let conn = watcher
                        .watch(builder.serve_connection_with_upgrades(TokioIo::new(stream), service).into_owned());
                    tokio::select! {
                        r = conn => if let Err(e) = r {
                            tracing::debug!(error = %e, "connection ended with an error");
                        },
                        _ = evict.cancelled() => {}
                    }
                });
            }
        }
    }
    drop(listener);
    graceful.shutdown().await;
}
