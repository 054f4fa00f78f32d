//! The viewers: one WebSocket client per session (ours or Foxglove's),
//! counting what arrives and steering the leader now and then.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use formation_core::rng::SplitMix64;
use futures_util::{SinkExt, StreamExt};
use serde_json::{json, Value};
use tokio_tungstenite::tungstenite::Message;

use crate::Args;

/// What the viewers count, shared.
#[derive(Default)]
pub(crate) struct Counts {
    pub(crate) measuring: AtomicBool,
    pub(crate) frames: AtomicU64,
    /// Bytes of the messages that carry states (all of a state's channels on Foxglove's).
    pub(crate) state_bytes: AtomicU64,
    pub(crate) acks: AtomicU64,
    pub(crate) errors: AtomicU64,
    pub(crate) disconnects: AtomicU64,
    /// Viewers the server refused at the door (`503 over_capacity`).
    pub(crate) refused: AtomicU64,
    pub(crate) latencies_ms: Mutex<Vec<f64>>,
    /// From a command's send to its ack: the round trip alone.
    pub(crate) ack_latencies_ms: Mutex<Vec<f64>>,
}

impl Counts {
    /// A viewer that could not connect: refused at the door, or cut off.
    fn failed_to_connect(&self, e: &tokio_tungstenite::tungstenite::Error) {
        match e {
            tokio_tungstenite::tungstenite::Error::Http(r) if r.status().as_u16() == 503 => {
                self.refused.fetch_add(1, Ordering::Relaxed)
            }
            _ => self.disconnects.fetch_add(1, Ordering::Relaxed),
        };
    }
}

/// The socket's settings: reads into a 16 KiB buffer. Tungstenite zeroes
/// its whole read buffer (128 KiB by default) before every read, which
/// was nearly half of the tool's CPU with hundreds of viewers of 3.5 kB
/// frames, taken from the server it measures on the same cores.
fn small_reads() -> tokio_tungstenite::tungstenite::protocol::WebSocketConfig {
    tokio_tungstenite::tungstenite::protocol::WebSocketConfig::default().read_buffer_size(16 << 10)
}

pub(crate) async fn viewer(ws_url: String, args: Args, counts: Arc<Counts>, stop: Arc<AtomicBool>, seed: u64) {
    let mut ws = match tokio_tungstenite::connect_async_with_config(&ws_url, Some(small_reads()), true).await {
        Ok((ws, _)) => ws,
        Err(e) => return counts.failed_to_connect(&e),
    };
    let mut rng = SplitMix64::new(seed);
    // Spread the commands of all viewers evenly over the interval.
    let first = Duration::from_secs_f64(rng.uniform(0.0, args.command_interval));
    let mut next_command = tokio::time::Instant::now() + first;
    let mut request = 0u64;
    // (request id, sent at) awaiting its ack; then (tick, sent at) awaiting its frame.
    let mut awaiting_ack: Option<(u64, Instant)> = None;
    let mut awaiting_frame: Option<(u64, Instant)> = None;
    while !stop.load(Ordering::Relaxed) {
        tokio::select! {
            m = ws.next() => {
                // A state frame's size and tick, read without decoding the rest.
                let (text, state) = match m {
                    Some(Ok(Message::Text(t))) => {
                        let state = t.starts_with("{\"type\":\"state\"").then(|| {
                            let tick = t.find("\"tick\":").and_then(|i| {
                                let rest = &t[i + 7..];
                                rest[..rest.find(',').unwrap_or(rest.len())].parse::<u64>().ok()
                            });
                            (t.len(), tick)
                        });
                        (t, state)
                    }
                    // The binary frame's tick is the u64 at offset 32.
                    Some(Ok(Message::Binary(b))) if b.starts_with(b"FST1") && b.len() >= 40 => {
                        (Default::default(), Some((b.len(), Some(u64::from_le_bytes(b[32..40].try_into().expect("eight bytes"))))))
                    }
                    Some(Ok(_)) => continue,
                    _ => { counts.disconnects.fetch_add(1, Ordering::Relaxed); return; }
                };
                if let Some((len, t)) = state {
                    if counts.measuring.load(Ordering::Relaxed) {
                        counts.frames.fetch_add(1, Ordering::Relaxed);
                        counts.state_bytes.fetch_add(len as u64, Ordering::Relaxed);
                    }
                    if let Some((tick, sent)) = awaiting_frame {
                        if t.is_some_and(|t| t >= tick) {
                            if counts.measuring.load(Ordering::Relaxed) {
                                counts.latencies_ms.lock().unwrap().push(sent.elapsed().as_secs_f64() * 1e3);
                            }
                            awaiting_frame = None;
                        }
                    }
                } else if text.starts_with("{\"type\":\"ack\"") || text.starts_with("{\"type\":\"error\"") {
                    let v: Value = serde_json::from_str(&text).unwrap_or(Value::Null);
                    if let Some((id, sent)) = awaiting_ack {
                        if v["request_id"].as_u64() == Some(id) {
                            awaiting_ack = None;
                            if v["type"] == "ack" {
                                counts.acks.fetch_add(1, Ordering::Relaxed);
                                if counts.measuring.load(Ordering::Relaxed) {
                                    counts.ack_latencies_ms.lock().unwrap().push(sent.elapsed().as_secs_f64() * 1e3);
                                }
                                awaiting_frame = v["tick"].as_u64().map(|t| (t, sent));
                            } else {
                                counts.errors.fetch_add(1, Ordering::Relaxed);
                            }
                        }
                    }
                }
            }
            _ = tokio::time::sleep_until(next_command) => {
                next_command += Duration::from_secs_f64(args.command_interval);
                if awaiting_ack.is_some() || awaiting_frame.is_some() { continue; }
                request += 1;
                let target = json!({ "x": rng.uniform(-50.0, 50.0), "y": rng.uniform(-50.0, 50.0) });
                let cmd = json!({ "type": "set_leader", "request_id": request, "leader": { "mode": "go_to", "target": target } });
                awaiting_ack = Some((request, Instant::now()));
                if ws.send(Message::Text(cmd.to_string().into())).await.is_err() {
                    counts.disconnects.fetch_add(1, Ordering::Relaxed);
                    return;
                }
            }
        }
    }
    let _ = ws.close(None).await;
}

/// A Foxglove client: subscribes to `--foxglove-topics`, counts a state per
/// `/tf` message and the bytes of every message data, and now and
/// then publishes a goal pose, timing it to the first state after the
/// session reports the leader's new mode on `/events`.
pub(crate) async fn foxglove_viewer(ws_url: String, args: Args, counts: Arc<Counts>, stop: Arc<AtomicBool>, seed: u64) {
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let mut req = ws_url.into_client_request().expect("a WebSocket URL");
    req.headers_mut().insert("Sec-WebSocket-Protocol", "foxglove.websocket.v1".parse().expect("a header value"));
    let mut ws = match tokio_tungstenite::connect_async_with_config(req, Some(small_reads()), true).await {
        Ok((ws, _)) => ws,
        Err(e) => return counts.failed_to_connect(&e),
    };
    let mut rng = SplitMix64::new(seed);
    let first = Duration::from_secs_f64(rng.uniform(0.0, args.command_interval));
    let mut next_command = tokio::time::Instant::now() + first;
    // Subscription id (= index) of each topic, once advertised.
    let mut topics: Vec<String> = Vec::new();
    let mut advertised_goal = false;
    let mut awaiting_event: Option<Instant> = None;
    let mut awaiting_state: Option<Instant> = None;
    while !stop.load(Ordering::Relaxed) {
        tokio::select! {
            m = ws.next() => {
                let measuring = counts.measuring.load(Ordering::Relaxed);
                match m {
                    Some(Ok(Message::Text(t))) => {
                        let v: Value = serde_json::from_str(&t).unwrap_or(Value::Null);
                        if v["op"] == "advertise" && topics.is_empty() {
                            let channels = v["channels"].as_array().cloned().unwrap_or_default();
                            let wanted = |t: &str| args.foxglove_topics == "all" || args.foxglove_topics.split(',').any(|w| w == t);
                            let subs: Vec<Value> = channels
                                .iter()
                                .enumerate()
                                .filter(|(_, c)| wanted(c["topic"].as_str().unwrap_or_default()))
                                .map(|(i, c)| json!({ "id": i, "channelId": c["id"] }))
                                .collect();
                            topics = channels.iter().map(|c| c["topic"].as_str().unwrap_or_default().to_string()).collect();
                            let sub = json!({ "op": "subscribe", "subscriptions": subs });
                            let adv = json!({ "op": "advertise", "channels": [{ "id": 1, "topic": "/move_base_simple/goal", "encoding": "json", "schemaName": "geometry_msgs/PoseStamped" }] });
                            if ws.send(Message::Text(sub.to_string().into())).await.is_err() || ws.send(Message::Text(adv.to_string().into())).await.is_err() {
                                counts.disconnects.fetch_add(1, Ordering::Relaxed);
                                return;
                            }
                            advertised_goal = true;
                        } else if v["op"] == "status" && v["level"].as_u64() == Some(2) {
                            counts.errors.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    Some(Ok(Message::Binary(b))) => {
                        if b.len() < 13 || b[0] != 1 { continue; }
                        let sub = u32::from_le_bytes([b[1], b[2], b[3], b[4]]) as usize;
                        let topic = topics.get(sub).map(String::as_str).unwrap_or_default();
                        if measuring {
                            counts.state_bytes.fetch_add(b.len() as u64, Ordering::Relaxed);
                        }
                        // A state is counted by its /tf, which every layout showing
                        // the 3D scene takes.
                        if topic == "/tf" {
                            if measuring {
                                counts.frames.fetch_add(1, Ordering::Relaxed);
                            }
                            if let Some(sent) = awaiting_state.take() {
                                if measuring {
                                    counts.latencies_ms.lock().unwrap().push(sent.elapsed().as_secs_f64() * 1e3);
                                }
                            }
                        } else if topic == "/events" && awaiting_event.is_some() {
                            let payload = std::str::from_utf8(&b[13..]).unwrap_or_default();
                            if payload.contains("\"kind\":\"leader_mode\"") && payload.contains("\"source\":\"foxglove\"") {
                                counts.acks.fetch_add(1, Ordering::Relaxed);
                                awaiting_state = awaiting_event.take();
                            }
                        }
                    }
                    Some(Ok(_)) => {}
                    _ => { counts.disconnects.fetch_add(1, Ordering::Relaxed); return; }
                }
            }
            _ = tokio::time::sleep_until(next_command) => {
                next_command += Duration::from_secs_f64(args.command_interval);
                if !advertised_goal || awaiting_event.is_some() || awaiting_state.is_some() { continue; }
                let goal = json!({
                    "header": { "frame_id": "world", "stamp": { "sec": 0, "nsec": 0 } },
                    "pose": { "position": { "x": rng.uniform(-50.0, 50.0), "y": rng.uniform(-50.0, 50.0), "z": 0 }, "orientation": { "x": 0, "y": 0, "z": 0, "w": 1 } },
                });
                let mut data = vec![1u8, 1, 0, 0, 0];
                data.extend_from_slice(goal.to_string().as_bytes());
                awaiting_event = Some(Instant::now());
                if ws.send(Message::Binary(data.into())).await.is_err() {
                    counts.disconnects.fetch_add(1, Ordering::Relaxed);
                    return;
                }
            }
        }
    }
    let _ = ws.close(None).await;
}
