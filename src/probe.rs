//! The health probe (`formation-server healthcheck`): asks a server on
//! this machine for `/healthz`, over plain HTTP or TLS, with blocking std
//! sockets and no runtime, so that a container's HEALTHCHECK needs no
//! curl.
//!
//! Over TLS it does not verify the certificate: it checks that the server
//! answers, not who it is, and the server it asks is its own machine's
//! (the certificate names the server's public name, not the loopback
//! address the probe dials). The handshake's signatures are still checked.

use std::io::{Read, Write};
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr, TcpStream, ToSocketAddrs};
use std::sync::Arc;
use std::time::Duration;

use tokio_rustls::rustls;
use tokio_rustls::rustls::client::danger::{HandshakeSignatureValid, ServerCertVerified, ServerCertVerifier};
use tokio_rustls::rustls::pki_types::{CertificateDer, ServerName, UnixTime};

/// What to probe: a host and port, over TLS or not.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Target {
    /// `host:port`, as given or as the server listens.
    pub authority: String,
    pub tls: bool,
}

/// Why the probe got no 200 from `/healthz`; each names the URL.
#[derive(Debug, thiserror::Error)]
pub enum ProbeError {
    /// A URL with a scheme other than `http` or `https`.
    #[error("{url}: the scheme is {scheme:?}; give http:// or https://")]
    Scheme { url: String, scheme: String },
    /// A URL without a port.
    #[error("{0}: give the port, as in 127.0.0.1:8080")]
    NoPort(String),
    /// The server listens on port 0, which names no port to ask.
    #[error("the server listens on {0}, a port chosen at start; give --url")]
    EphemeralPort(SocketAddr),
    /// No connection, or it broke.
    #[error("{url}: {source}")]
    Io { url: String, source: std::io::Error },
    /// The name has no address.
    #[error("{0}: the name has no address")]
    NoAddress(String),
    /// The TLS handshake could not start.
    #[error("{url}: {source}")]
    Tls { url: String, source: rustls::Error },
    /// An HTTP answer other than 200.
    #[error("{url} answered {status:?}")]
    Status { url: String, status: String },
    /// An answer that is not HTTP.
    #[error("{url} answered {got:?}, which is not HTTP{hint}")]
    NotHttp { url: String, got: String, hint: &'static str },
}

impl Target {
    /// `host:port`, `http://host:port` or `https://host:port` (a path after
    /// the authority is ignored).
    ///
    /// # Errors
    ///
    /// Another scheme, or no port.
    pub fn parse(url: &str) -> Result<Target, ProbeError> {
        let (tls, rest) = match url.split_once("://") {
            Some(("http", rest)) => (false, rest),
            Some(("https", rest)) => (true, rest),
            Some((scheme, _)) => return Err(ProbeError::Scheme { url: url.into(), scheme: scheme.into() }),
            None => (false, url),
        };
        let authority = rest.split('/').next().unwrap_or("");
        if authority.rsplit_once(':').is_none_or(|(_, port)| port.is_empty() || port.contains(']')) {
            return Err(ProbeError::NoPort(url.into()));
        }
        Ok(Target { authority: authority.to_string(), tls })
    }

    /// The server that listens on `listen`, asked on loopback when it
    /// listens on every interface.
    ///
    /// # Errors
    ///
    /// It listens on port 0, which names no port to ask.
    pub fn listening_on(listen: SocketAddr, tls: bool) -> Result<Target, ProbeError> {
        if listen.port() == 0 {
            return Err(ProbeError::EphemeralPort(listen));
        }
        Ok(Target { authority: reachable(listen).to_string(), tls })
    }

    fn url(&self) -> String {
        format!("{}://{}/healthz", if self.tls { "https" } else { "http" }, self.authority)
    }
}

/// Where a client on this machine reaches a server that listens on
/// `listen`: loopback when it listens on every interface.
pub fn reachable(listen: SocketAddr) -> SocketAddr {
    match listen.ip() {
        IpAddr::V4(ip) if ip.is_unspecified() => SocketAddr::new(Ipv4Addr::LOCALHOST.into(), listen.port()),
        IpAddr::V6(ip) if ip.is_unspecified() => SocketAddr::new(Ipv6Addr::LOCALHOST.into(), listen.port()),
        _ => listen,
    }
}

/// Asks `target` for `/healthz`; `Ok` when it answers 200 within `timeout`
/// (for connecting, and again for the answer).
///
/// # Errors
///
/// No connection, a failed handshake, or another answer; the message
/// names the URL.
pub fn healthz(target: &Target, timeout: Duration) -> Result<(), ProbeError> {
    let url = target.url();
    let io = |source: std::io::Error| ProbeError::Io { url: url.clone(), source };
    let addr =
        target.authority.to_socket_addrs().map_err(io)?.next().ok_or_else(|| ProbeError::NoAddress(url.clone()))?;
    let tcp = TcpStream::connect_timeout(&addr, timeout).map_err(io)?;
    tcp.set_read_timeout(Some(timeout)).map_err(io)?;
    tcp.set_write_timeout(Some(timeout)).map_err(io)?;
    let request = format!("GET /healthz HTTP/1.1\r\nHost: {}\r\nConnection: close\r\n\r\n", target.authority);
    let reply = if target.tls {
        let tls = |source: rustls::Error| ProbeError::Tls { url: url.clone(), source };
        let config = tls_config().map_err(tls)?;
        let name = ServerName::from(addr.ip());
        let conn = rustls::ClientConnection::new(config, name).map_err(tls)?;
        exchange(rustls::StreamOwned::new(conn, tcp), &request)
    } else {
        exchange(tcp, &request)
    }
    .map_err(io)?;
    let status = reply.lines().next().unwrap_or("");
    if status.split_whitespace().nth(1) == Some("200") {
        Ok(())
    } else if status.starts_with("HTTP/") {
        Err(ProbeError::Status { url, status: status.to_string() })
    } else {
        let hint = if target.tls { "" } else { " (is it serving TLS? then give https://)" };
        Err(ProbeError::NotHttp { url, got: status.chars().take(40).collect(), hint })
    }
}

/// Sends the request and reads the answer's head: up to the end of the
/// headers, the close, or 16 KiB. A TLS peer that closes without
/// `close_notify` after answering is not an error here.
fn exchange(mut stream: impl Read + Write, request: &str) -> std::io::Result<String> {
    stream.write_all(request.as_bytes())?;
    stream.flush()?;
    let mut reply = Vec::new();
    let mut buf = [0u8; 4096];
    while reply.len() < 16 * 1024 && !reply.windows(4).any(|w| w == b"\r\n\r\n") {
        match stream.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => reply.extend_from_slice(&buf[..n]),
            Err(e) if !reply.is_empty() && e.kind() == std::io::ErrorKind::UnexpectedEof => break,
            Err(e) => return Err(e),
        }
    }
    Ok(String::from_utf8_lossy(&reply).into_owned())
}

fn tls_config() -> Result<Arc<rustls::ClientConfig>, rustls::Error> {
    // ring, as the server's own TLS (http/connections.rs says why).
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = rustls::ClientConfig::builder_with_provider(provider.clone())
        .with_safe_default_protocol_versions()?
        .dangerous()
        .with_custom_certificate_verifier(Arc::new(AnyCertificate(provider)))
        .with_no_client_auth();
    Ok(Arc::new(config))
}

/// Takes whatever certificate the server shows (see the module's note),
/// and checks the handshake's signatures as any client does.
#[derive(Debug)]
struct AnyCertificate(Arc<rustls::crypto::CryptoProvider>);

impl ServerCertVerifier for AnyCertificate {
    fn verify_server_cert(
        &self,
        _end_entity: &CertificateDer<'_>,
        _intermediates: &[CertificateDer<'_>],
        _server_name: &ServerName<'_>,
        _ocsp_response: &[u8],
        _now: UnixTime,
    ) -> Result<ServerCertVerified, rustls::Error> {
        Ok(ServerCertVerified::assertion())
    }

    fn verify_tls12_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &rustls::DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls12_signature(message, cert, dss, &self.0.signature_verification_algorithms)
    }

    fn verify_tls13_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &rustls::DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls13_signature(message, cert, dss, &self.0.signature_verification_algorithms)
    }

    fn supported_verify_schemes(&self) -> Vec<rustls::SignatureScheme> {
        self.0.signature_verification_algorithms.supported_schemes()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_and_listen_addresses_become_targets() {
        let t = |a: &str, tls| Target { authority: a.to_string(), tls };
        assert_eq!(Target::parse("127.0.0.1:8080").unwrap(), t("127.0.0.1:8080", false));
        assert_eq!(Target::parse("http://localhost:9/").unwrap(), t("localhost:9", false));
        assert_eq!(Target::parse("https://[::1]:8443/healthz").unwrap(), t("[::1]:8443", true));
        assert!(Target::parse("ftp://h:1").unwrap_err().to_string().contains("ftp"));
        assert!(Target::parse("http://localhost").unwrap_err().to_string().contains("port"));
        assert!(Target::parse("[::1]").unwrap_err().to_string().contains("port"));
        let on = |a: &str, tls| Target::listening_on(a.parse().unwrap(), tls);
        assert_eq!(on("0.0.0.0:8080", false).unwrap(), t("127.0.0.1:8080", false));
        assert_eq!(on("[::]:8443", true).unwrap(), t("[::1]:8443", true));
        assert_eq!(on("10.1.2.3:80", false).unwrap(), t("10.1.2.3:80", false));
        assert!(on("0.0.0.0:0", false).unwrap_err().to_string().contains("--url"));
    }
}
