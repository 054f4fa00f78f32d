//! Byte pipes between two nodes over NATS: what lets a node that does not
//! own a session serve it. The node a client reached (the edge) opens a
//! pipe to the session's owner and speaks plain HTTP/1.1 through it; the
//! owner serves the pipe with the same router as a TCP connection. Every
//! route, a streamed download with its `Range`, and a WebSocket upgrade
//! (ours or Foxglove's) then work unchanged through a node that does not
//! own the session, and a pipe carries data only while its client is
//! connected.
//!
//! Each node subscribes once, to `formation.pipe.<node>.>`; a pipe is
//! named `<opener>.<n>`, and the frames for its far end go to
//! `formation.pipe.<far node>.<opener>.<n>`. A frame is one NATS message:
//! a kind byte, then
//!
//! - `OPEN`: the client's address as text (opener to owner);
//! - `DATA`: a sequence number (u64, little-endian) and up to
//!   [`CHUNK`] bytes;
//! - `CREDIT`: a byte count (u64) the receiver has passed on;
//! - `FIN`: the sender writes no more; `RST`: the pipe is over;
//!   `PING`: nothing, to show the sender is alive.
//!
//! Flow control is by credit: a sender has [`WINDOW`] bytes in flight at
//! most (each frame counted with [`FRAME_COST`] on top of its bytes), and
//! the receiver gives credit back as it passes bytes on, so a slow client
//! holds back its owner like a slow TCP peer, and neither side buffers
//! more than a window. NATS keeps one publisher's messages in order; a
//! frame lost (a reconnect, a slow consumer) shows as a gap in the
//! sequence, and the pipe is reset rather than corrupted. A peer heard
//! from for [`DEAD_AFTER`] is taken for gone.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use bytes::{BufMut, Bytes, BytesMut};
use futures_util::StreamExt;
use tokio::io::{AsyncReadExt, AsyncWriteExt, DuplexStream};
use tokio::sync::mpsc;
use tokio::time::Instant;

use super::stats::{ClusterStats, Rejected};

/// The most bytes one `DATA` frame carries.
pub const CHUNK: usize = 32 * 1024;
/// The most bytes (with [`FRAME_COST`] each frame) in flight one way.
pub const WINDOW: u64 = 1024 * 1024;
/// What each frame counts against the window besides its bytes, so that
/// many small frames cannot overrun the receiver either.
pub const FRAME_COST: u64 = 64;
/// A pipe idle this long sends a `PING`.
pub const PING_EVERY: Duration = Duration::from_secs(1);
/// A pipe that hears nothing from its far end for this long is reset.
pub const DEAD_AFTER: Duration = Duration::from_secs(5);

const OPEN: u8 = 1;
const DATA: u8 = 2;
const CREDIT: u8 = 3;
const FIN: u8 = 4;
const RST: u8 = 5;
const PING: u8 = 6;

/// One frame, parsed.
#[derive(Debug, Clone, PartialEq)]
enum Frame {
    Open(String),
    Data(u64, Bytes),
    Credit(u64),
    Fin,
    Rst,
    Ping,
}

impl Frame {
    fn parse(mut b: Bytes) -> Option<Frame> {
        if b.is_empty() {
            return None;
        }
        let kind = b[0];
        let _ = b.split_to(1);
        let number = |b: &Bytes| -> Option<u64> { Some(u64::from_le_bytes(b.get(..8)?.try_into().ok()?)) };
        Some(match kind {
            OPEN => Frame::Open(String::from_utf8(b.to_vec()).ok()?),
            DATA => {
                let seq = number(&b)?;
                let data = b.slice(8..);
                if data.is_empty() || data.len() > CHUNK {
                    return None;
                }
                Frame::Data(seq, data)
            }
            CREDIT if b.len() == 8 => Frame::Credit(number(&b)?),
            FIN if b.is_empty() => Frame::Fin,
            RST if b.is_empty() => Frame::Rst,
            PING if b.is_empty() => Frame::Ping,
            _ => return None,
        })
    }

    fn encode(&self) -> Bytes {
        let mut out = BytesMut::with_capacity(16);
        match self {
            Frame::Open(peer) => {
                out.put_u8(OPEN);
                out.put_slice(peer.as_bytes());
            }
            Frame::Data(seq, data) => {
                out.reserve(data.len());
                out.put_u8(DATA);
                out.put_u64_le(*seq);
                out.put_slice(data);
            }
            Frame::Credit(n) => {
                out.put_u8(CREDIT);
                out.put_u64_le(*n);
            }
            Frame::Fin => out.put_u8(FIN),
            Frame::Rst => out.put_u8(RST),
            Frame::Ping => out.put_u8(PING),
        }
        out.freeze()
    }
}

/// A pipe the far end opened, for the owner to serve.
pub struct Accepted {
    pub io: DuplexStream,
    /// The client's address, as the edge saw it.
    pub peer: SocketAddr,
    /// The node that opened it.
    pub from: String,
}

/// This node's pipes.
#[derive(Clone)]
pub struct Pipes {
    inner: Arc<Inner>,
}

struct Inner {
    client: async_nats::Client,
    node: String,
    next: AtomicU64,
    /// The open pipes by name (`<opener>.<n>`): their far node and the
    /// channel to their task. A std mutex, held only to look up, insert
    /// or remove.
    open: Mutex<HashMap<String, (String, mpsc::UnboundedSender<Frame>)>>,
    stats: Arc<ClusterStats>,
}

/// Why a pipe could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum PipeError {
    #[error("NATS: {0}")]
    Nats(String),
}

impl Pipes {
    /// Subscribes to this node's pipe subject; the pipes other nodes open
    /// come out of the returned channel.
    pub async fn start(
        client: async_nats::Client,
        node: String,
        stats: Arc<ClusterStats>,
    ) -> Result<(Pipes, mpsc::Receiver<Accepted>), PipeError> {
        let prefix = format!("formation.pipe.{node}.");
        let sub = client.subscribe(format!("{prefix}>")).await.map_err(|e| PipeError::Nats(e.to_string()))?;
        let pipes =
            Pipes { inner: Arc::new(Inner { client, node, next: AtomicU64::new(1), open: Mutex::default(), stats }) };
        let (accepted_tx, accepted_rx) = mpsc::channel(256);
        tokio::spawn(pipes.clone().dispatch(sub, prefix, accepted_tx));
        Ok((pipes, accepted_rx))
    }

    fn table(&self) -> std::sync::MutexGuard<'_, HashMap<String, (String, mpsc::UnboundedSender<Frame>)>> {
        self.inner.open.lock().expect("the pipe table is never poisoned")
    }

    /// Pipes open now.
    pub fn open_count(&self) -> usize {
        self.table().len()
    }

    /// Opens a pipe to `node` for a client at `peer`; the far end serves
    /// it. Data may be written at once: the far end is told of the pipe
    /// before any of it.
    pub async fn open(&self, node: &str, peer: SocketAddr) -> Result<DuplexStream, PipeError> {
        let n = self.inner.next.fetch_add(1, Ordering::Relaxed);
        let name = format!("{}.{n}", self.inner.node);
        let (tx, rx) = mpsc::unbounded_channel();
        let (app, pump) = tokio::io::duplex(2 * CHUNK);
        let far = format!("formation.pipe.{node}.{name}");
        // In the table first: the far end's answer may come before the
        // publish returns.
        self.table().insert(name.clone(), (node.to_string(), tx));
        if let Err(e) = self.inner.client.publish(far.clone(), Frame::Open(peer.to_string()).encode()).await {
            self.table().remove(&name);
            return Err(PipeError::Nats(e.to_string()));
        }
        self.inner.stats.pipes_opened.inc();
        tokio::spawn(self.clone().run(name, far, pump, rx));
        Ok(app)
    }

    /// Resets every pipe to `node` (it left the cluster).
    pub fn reset_node(&self, node: &str) {
        for (_, (far, tx)) in self.table().iter() {
            if far == node {
                let _ = tx.send(Frame::Rst);
            }
        }
    }

    /// Hands each frame to its pipe; opens the pipes other nodes ask for.
    /// Never waits on a pipe: a frame its pipe cannot take is a protocol
    /// violation the pipe's task sees, not a stall of every pipe.
    async fn dispatch(self, mut sub: async_nats::Subscriber, prefix: String, accepted: mpsc::Sender<Accepted>) {
        while let Some(msg) = sub.next().await {
            let stats = &self.inner.stats;
            let Some(name) = msg.subject.as_str().strip_prefix(&prefix).map(str::to_string) else {
                stats.reject(Rejected::Malformed);
                continue;
            };
            let Some((opener, _)) = name.split_once('.').filter(|(o, n)| !o.is_empty() && n.parse::<u64>().is_ok())
            else {
                stats.reject(Rejected::Malformed);
                continue;
            };
            let opener = opener.to_string();
            let Some(frame) = Frame::parse(msg.payload) else {
                stats.reject(Rejected::Malformed);
                continue;
            };
            let known = self.table().get(&name).map(|(_, tx)| tx.clone());
            match (known, frame) {
                (Some(tx), frame) => {
                    let _ = tx.send(frame);
                }
                (None, Frame::Open(peer)) if opener != self.inner.node => {
                    let Ok(peer) = peer.parse::<SocketAddr>() else {
                        stats.reject(Rejected::Malformed);
                        continue;
                    };
                    let (tx, rx) = mpsc::unbounded_channel();
                    let (app, pump) = tokio::io::duplex(2 * CHUNK);
                    let far = format!("formation.pipe.{opener}.{name}");
                    self.table().insert(name.clone(), (opener.clone(), tx));
                    stats.pipes_accepted.inc();
                    // Tells the opener at once that it was heard.
                    let _ = self.inner.client.publish(far.clone(), Frame::Ping.encode()).await;
                    tokio::spawn(self.clone().run(name, far, pump, rx));
                    if accepted.try_send(Accepted { io: app, peer, from: opener }).is_err() {
                        stats.reject(Rejected::Overloaded);
                    }
                }
                (None, Frame::Rst) => stats.reject(Rejected::UnknownPipe),
                (None, _) => {
                    // A pipe that ended here, or never was: tell the far
                    // end, which may not know.
                    stats.reject(Rejected::UnknownPipe);
                    if opener != self.inner.node {
                        let _ = self
                            .inner
                            .client
                            .publish(format!("formation.pipe.{opener}.{name}"), Frame::Rst.encode())
                            .await;
                    }
                }
            }
        }
    }

    /// One pipe's task: the local end's bytes out as `DATA` within the
    /// credit, the far end's frames in; ends when both ways are finished,
    /// on a reset, or when the far end falls silent.
    async fn run(self, name: String, far: String, pump: DuplexStream, mut rx: mpsc::UnboundedReceiver<Frame>) {
        let client = self.inner.client.clone();
        let stats = self.inner.stats.clone();
        let (mut rd, wr) = tokio::io::split(pump);
        // The writer passes the far end's bytes on and gives credit back.
        let granted = Arc::new(AtomicU64::new(0));
        let (to_writer, writer_rx) = mpsc::unbounded_channel::<Option<Bytes>>();
        let mut writer = tokio::spawn(pass_on(wr, writer_rx, client.clone(), far.clone(), granted.clone()));
        let mut credit = WINDOW;
        let (mut seq_out, mut seq_in, mut received) = (0u64, 0u64, 0u64);
        let (mut local_done, mut far_done) = (false, false);
        let mut buf = vec![0u8; CHUNK];
        let mut heard = Instant::now();
        let mut sent = Instant::now();
        let mut ticker = tokio::time::interval(PING_EVERY / 2);
        ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut reset = false;
        let mut writer_done = false;
        loop {
            if local_done && far_done && writer_done {
                break;
            }
            let room = credit.saturating_sub(FRAME_COST).min(CHUNK as u64) as usize;
            tokio::select! {
                frame = rx.recv() => {
                    let Some(frame) = frame else { reset = true; break };
                    heard = Instant::now();
                    match frame {
                        Frame::Data(seq, data) => {
                            received += data.len() as u64 + FRAME_COST;
                            if seq != seq_in || far_done || received - granted.load(Ordering::Acquire) > WINDOW {
                                stats.reject(Rejected::PipeProtocol);
                                reset = true;
                                break;
                            }
                            seq_in += 1;
                            let _ = to_writer.send(Some(data));
                        }
                        Frame::Credit(n) => credit = credit.saturating_add(n).min(WINDOW),
                        Frame::Fin => {
                            far_done = true;
                            let _ = to_writer.send(None);
                        }
                        Frame::Rst => break,
                        Frame::Ping => {}
                        Frame::Open(_) => {
                            stats.reject(Rejected::PipeProtocol);
                            reset = true;
                            break;
                        }
                    }
                }
                n = rd.read(&mut buf[..room.max(1)]), if !local_done && room > 0 => {
                    let frame = match n {
                        Ok(0) | Err(_) => {
                            local_done = true;
                            Frame::Fin
                        }
                        Ok(n) => {
                            credit -= n as u64 + FRAME_COST;
                            seq_out += 1;
                            stats.pipe_bytes_out.add(n as u64);
                            Frame::Data(seq_out - 1, Bytes::copy_from_slice(&buf[..n]))
                        }
                    };
                    if client.publish(far.clone(), frame.encode()).await.is_err() {
                        reset = true;
                        break;
                    }
                    sent = Instant::now();
                }
                done = &mut writer, if !writer_done => {
                    writer_done = true;
                    if !matches!(done, Ok(true)) {
                        // The local end stopped reading: nothing more can be passed on.
                        reset = true;
                        break;
                    }
                }
                _ = ticker.tick() => {
                    if heard.elapsed() > DEAD_AFTER {
                        stats.pipes_timed_out.inc();
                        reset = true;
                        break;
                    }
                    if sent.elapsed() >= PING_EVERY {
                        let _ = client.publish(far.clone(), Frame::Ping.encode()).await;
                        sent = Instant::now();
                    }
                }
            }
        }
        if reset {
            let _ = client.publish(far, Frame::Rst.encode()).await;
        }
        if !writer_done {
            writer.abort();
        }
        self.table().remove(&name);
    }
}

/// A pipe's writer: the far end's bytes (`Some`) into the local end until
/// its end (`None`), counting what it took into `granted` and giving that
/// back to the far end as credit. Returns whether the local end took all.
async fn pass_on(
    mut wr: tokio::io::WriteHalf<DuplexStream>,
    mut rx: mpsc::UnboundedReceiver<Option<Bytes>>,
    client: async_nats::Client,
    far: String,
    granted: Arc<AtomicU64>,
) -> bool {
    let mut owed = 0u64;
    while let Some(item) = rx.recv().await {
        match item {
            Some(data) => {
                if wr.write_all(&data).await.is_err() {
                    return false;
                }
                let cost = data.len() as u64 + FRAME_COST;
                granted.fetch_add(cost, Ordering::AcqRel);
                owed += cost;
                // A quarter of the window at a time: the far end
                // still has three quarters to send on meanwhile,
                // and a stream of small frames costs one credit
                // message per 256 KiB rather than one per frame.
                if owed >= WINDOW / 4 {
                    if client.publish(far.clone(), Frame::Credit(owed).encode()).await.is_err() {
                        return false;
                    }
                    owed = 0;
                }
            }
            None => {
                let _ = wr.shutdown().await;
                return true;
            }
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_and_malformed_ones_are_refused() {
        for f in [
            Frame::Open("127.0.0.1:5".into()),
            Frame::Data(7, Bytes::from_static(b"hello")),
            Frame::Credit(1 << 40),
            Frame::Fin,
            Frame::Rst,
            Frame::Ping,
        ] {
            assert_eq!(Frame::parse(f.encode()), Some(f));
        }
        for bad in [&b""[..], b"\x00", b"\x09", b"\x02\x01\x00", b"\x03\x01", b"\x04x", b"\x01\xff\xfe"] {
            assert_eq!(Frame::parse(Bytes::copy_from_slice(bad)), None, "{bad:?}");
        }
        // A data frame with nothing in it, or more than a chunk.
        assert_eq!(Frame::parse(Frame::Data(0, Bytes::new()).encode()), None);
        assert_eq!(Frame::parse(Frame::Data(0, Bytes::from(vec![0u8; CHUNK + 1])).encode()), None);
    }
}
