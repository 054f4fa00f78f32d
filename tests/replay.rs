//! A recording run again from its spec and commands: every recorded state
//! comes out the same, bit for bit; states a busy writer skipped are told
//! in the file, and `replay --fill` puts them back.

// The serialising lock is held across awaits on purpose: it is what makes
// these tests take turns.
#![allow(clippy::await_holding_lock)]

mod common;

use std::path::Path;
use std::time::Duration;

use common::recordings::*;
use common::{temp_dir, TestServer};
use formation_server::sinks::recorder::RecorderConfig;
use formation_server::Config;
use serde_json::{json, Value};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replay_reproduces_the_recorded_states_exactly() {
    let _serial = serial();
    let dir = temp_dir("replayed");
    let cfg = Config {
        demo: false,
        recorder: Some(RecorderConfig { dir: dir.clone(), rate_hz: 10.0, ..writers_that_keep_up() }),
        ..Config::default()
    };
    let srv = TestServer::start(cfg).await;
    // With the models beyond the paper too: their draws must come out the same.
    let id = srv
        .create(json!({
            "preset": "paper-fig10-passage", "rate_hz": 10, "real_time_factor": 40, "seed": 4,
            "params": { "sensing": { "obstacle_sigma": 0.05, "neighbour_sigma": 0.02, "miss": 0.05 } },
            "faults": [{ "vehicle": 2, "kind": "silent", "at": 1.0, "until": 3.0 }]
        }))
        .await;
    let mut ws = srv.ws(&format!("/v1/sessions/{id}/ws")).await;
    ws.next_of("description", Duration::from_secs(5)).await.unwrap();
    let pause = || tokio::time::sleep(Duration::from_millis(150));
    let commands = [
        json!({ "type": "add_obstacle", "request_id": 1, "obstacle": { "type": "circle", "center": { "x": -30.5, "y": 3.25 }, "radius": 2.5 } }),
        json!({ "type": "move_obstacle", "request_id": 2, "id": 100, "by": { "x": 0.1, "y": -0.3 } }),
        json!({ "type": "set_leader", "request_id": 3, "leader": { "mode": "velocity", "velocity": { "x": 0.7, "y": 0.2 } } }),
        json!({ "type": "update", "request_id": 4, "patch": { "gains": { "k_vl": 0.013, "rotation": false }, "leader_limits": { "max_speed": 1.5 } } }),
        json!({ "type": "replace_obstacle", "request_id": 5, "id": 100, "obstacle": { "type": "polygon", "vertices": [{ "x": -30, "y": 0 }, { "x": -26, "y": 0 }, { "x": -28, "y": 4 }] } }),
        json!({ "type": "update", "request_id": 6, "patch": { "rate_hz": 25 } }),
        json!({ "type": "set_leader", "request_id": 7, "leader": { "mode": "go_to", "target": { "x": 5, "y": -3 }, "speed": 0.9 } }),
        json!({ "type": "remove_obstacle", "request_id": 8, "id": 100 }),
        json!({ "type": "pause", "request_id": 9 }),
        json!({ "type": "resume", "request_id": 10 }),
        json!({ "type": "update", "request_id": 11, "patch": {
            "comm": { "loss": { "model": "bernoulli", "p": 0.2 }, "delay_steps": { "min": 1, "max": 3 }, "broadcast_hz": 5 },
            "actuation": { "max_wheel_speed": 0.8, "lag": 0.2 } } }),
        json!({ "type": "set_failure", "request_id": 12, "vehicle": 1, "failure": "drift" }),
        json!({ "type": "set_failure", "request_id": 13, "vehicle": 1, "failure": null }),
        json!({ "type": "update", "request_id": 14, "patch": { "comm": null } }),
    ];
    for (i, c) in commands.iter().enumerate() {
        let mut c = c.clone();
        if i == 1 || i == 4 || i == 7 {
            // The id the server gave the new obstacle.
            c["id"] = json!(srv
                .get(&format!("/v1/sessions/{id}/obstacles"))
                .await
                .as_array()
                .unwrap()
                .iter()
                .map(|o| o["id"].as_u64().unwrap())
                .max()
                .unwrap());
        }
        ws.send(c.clone()).await;
        let r = ws.reply_to(&c["request_id"], Duration::from_secs(5)).await;
        assert_eq!(r["type"], "ack", "{c}: {r}");
        pause().await;
    }
    let (s, _) = srv.call("PATCH", &format!("/v1/sessions/{id}"), Some(json!({ "paused": true }))).await;
    assert_eq!(s, 200);
    let (s, _) = srv.call("POST", &format!("/v1/sessions/{id}/advance"), Some(json!({ "steps": 37 }))).await;
    assert_eq!(s, 200);
    let entry = finish(&srv, id).await;
    let bytes = std::fs::read(dir.join(entry["name"].as_str().unwrap())).unwrap();

    let rec = formation_server::sinks::recorder::replay::Recording::read(&bytes).unwrap();
    assert!(rec.commands.len() >= commands.len(), "{} commands logged", rec.commands.len());
    let out = rec.replay().unwrap();
    assert_eq!(out.first_mismatch, None, "{out:?}");
    assert_eq!(out.states_compared, rec.states.len());
    assert!(out.states_compared > 100, "{out:?}");

    // Both kinds of recorded state are there, and both are checked: one
    // written exactly is held to the last bit, a rounded one to its digits.
    let exact: Vec<u64> = rec.states.iter().filter(|(_, s)| s.1).map(|(t, _)| *t).collect();
    assert!(exact.len() >= 2 && exact.len() * 5 < rec.states.len(), "{} exact of {}", exact.len(), rec.states.len());
    let spoil = |tick: u64, change: fn(f64) -> f64| {
        let mut r = rec.clone();
        let vehicles = &mut r.states.get_mut(&tick).unwrap().0;
        vehicles[0]["x"] = json!(change(vehicles[0]["x"].as_f64().unwrap()));
        r.replay().unwrap().first_mismatch
    };
    assert_eq!(spoil(exact[1], |x| f64::from_bits(x.to_bits() ^ 1)), Some(exact[1]), "the last bit");
    let rounded = rec.states.iter().find(|(_, s)| !s.1).map(|(t, _)| *t).unwrap();
    assert_eq!(spoil(rounded, |x| x + 1e-3), Some(rounded), "a millimetre");

    // The comparison can fail: without the gains change the states differ,
    // and without the drift too.
    let mut tampered = rec.clone();
    tampered.commands.retain(|c| c.event["kind"] != "failure_commanded");
    assert!(tampered.replay().unwrap().first_mismatch.is_some(), "the failure changed nothing");
    let mut tampered = rec.clone();
    tampered.commands.retain(|c| !(c.event["kind"] == "settings" && c.event["patch"]["gains"].is_object()));
    let bad = tampered.replay().unwrap();
    assert!(bad.first_mismatch.is_some(), "{bad:?}");

    // And from the command line.
    let file = dir.join(entry["name"].as_str().unwrap());
    let out =
        std::process::Command::new(env!("CARGO_BIN_EXE_formation-server")).arg("replay").arg(&file).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("every recorded state matches"));
}

/// When a recording has to skip states,
/// the file says which, so that a gap is never silent.
#[test]
fn skipped_states_are_told_in_the_file() {
    use formation_server::channels::StartInfo;
    use formation_server::sinks::recorder::{Record, RecorderPool};
    use formation_server::wire::StateFrame;
    use std::sync::Arc;
    let _serial = serial();
    let dir = temp_dir("skipped");
    let cfg = RecorderConfig { dir: dir.clone(), rate_hz: 1000.0, ..RecorderConfig::default() };
    let pool = RecorderPool::new(cfg, 1).unwrap();
    let mut world = formation_core::World::new(formation_core::presets::fig10_passage_looping()).unwrap();
    let start = StartInfo::for_world(&world, 7, None, "{}".into(), 1_000_000_000);
    let mut rec = pool.start(start);
    // Far faster than a writer can take them: the recording must thin out.
    let offered = 400;
    for _ in 0..offered {
        world.step();
        rec.send(Record::State(Arc::new(StateFrame::capture(7, &world, 0, false, true))));
    }
    let status = rec.status.clone();
    (rec.finish())();
    let dropped = status.lock().unwrap().dropped_states;
    assert!(dropped > 0, "the writer kept up with {offered} states offered at once; nothing to check");
    let file = recordings(&dir).into_iter().find(|p| p.extension().is_some_and(|e| e == "mcap")).expect("a recording");
    let bytes = std::fs::read(&file).unwrap();
    let (mut written, mut told, mut ranges) = (0u64, 0u64, Vec::new());
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let v: Value = serde_json::from_slice(&m.data).unwrap();
        match m.channel.topic.as_str() {
            "/vehicles" => written += 1,
            "/events" if v["kind"] == "states_skipped" => {
                let d: Value = serde_json::from_str(v["detail"].as_str().unwrap()).unwrap();
                told += d["states"].as_u64().unwrap();
                ranges.push((d["from_tick"].as_u64().unwrap(), d["to_tick"].as_u64().unwrap()));
                assert_eq!(v["source"], "recorder");
            }
            _ => {}
        }
    }
    assert_eq!(told, dropped, "every skipped state is told: {ranges:?}");
    assert_eq!(written + told, offered, "written {written}, told {told}");
    assert!(ranges.iter().all(|(a, b)| a <= b) && ranges.windows(2).all(|w| w[0].1 < w[1].0), "{ranges:?}");
}

#[test]
fn filling_a_thinned_recording_restores_every_state() {
    use formation_server::channels::StartInfo;
    use formation_server::sinks::recorder::replay::Recording;
    use formation_server::sinks::recorder::{write_recording, Record, RecorderPool};
    use formation_server::wire::{self, EventMessage, EventWire, ObstacleWire, StateFrame};

    use std::collections::BTreeMap;
    use std::sync::Arc;
    let _serial = serial();
    let spec = formation_core::presets::fig10_passage_looping();
    let rate = 1.0 / spec.params.dt;
    let mut full = wire::spec_to_wire(&spec);
    full.rate_hz = Some(rate);
    let mut world = formation_core::World::new(spec).unwrap();
    let start = StartInfo::for_world(&world, 7, None, serde_json::to_string(&full).unwrap(), 1_000_000_000);

    // A session's records: every state, with an obstacle added and the
    // leader sent elsewhere on the way (commands, as the session logs them).
    let mut records = Vec::new();
    let event = |world: &formation_core::World, event: EventWire| {
        Record::Event(Arc::new(EventMessage {
            seq: 1,
            tick: world.tick() + 1,
            sim_time: world.time(),
            source: "ws",
            event,
        }))
    };
    for _ in 0..600 {
        match world.tick() + 1 {
            150 => {
                let o: ObstacleWire = serde_json::from_value(
                    json!({ "type": "circle", "id": 100, "center": { "x": -20, "y": 1 }, "radius": 1.5 }),
                )
                .unwrap();
                world.add_obstacle(formation_core::ObstacleId(100), o.to_shape()).unwrap();
                records.push(event(&world, EventWire::ObstacleAdded { obstacle: o }));
            }
            // Somewhere near, so that the leader arrives (an event a step
            // reports, which a busy writer may skip too).
            250 => {
                let p = world.leader().position;
                let mode: wire::LeaderModeWire =
                    serde_json::from_value(json!({ "mode": "go_to", "target": { "x": p.x + 1.0, "y": p.y } })).unwrap();
                world.set_leader_mode(mode.to_core()).unwrap();
                records.push(event(&world, EventWire::LeaderMode { mode }));
            }
            400 => {
                let mode: wire::LeaderModeWire =
                    serde_json::from_value(json!({ "mode": "velocity", "velocity": { "x": 0.4, "y": -0.3 } })).unwrap();
                world.set_leader_mode(mode.to_core()).unwrap();
                records.push(event(&world, EventWire::LeaderMode { mode }));
            }
            _ => {}
        }
        world.step();
        for e in world.events() {
            records.push(Record::Event(Arc::new(EventMessage {
                seq: 1,
                tick: world.tick(),
                sim_time: world.time(),
                source: "sim",
                event: EventWire::from_step(e),
            })));
        }
        records.push(Record::State(Arc::new(StateFrame::capture(7, &world, 0, false, true))));
    }
    let step_events = records.iter().filter(|r| matches!(r, Record::Event(e) if e.source == "sim")).count();
    assert!(step_events > 0, "no step reported an event; nothing to skip");
    let states = records.iter().filter(|r| matches!(r, Record::State(_))).count() as u64;

    // The same records written whole, and thinned by a writer offered
    // them far faster than it can take them.
    let cfg = |dir: &Path| RecorderConfig { dir: dir.to_path_buf(), rate_hz: rate, ..RecorderConfig::default() };
    let (whole_dir, thin_dir) = (temp_dir("whole"), temp_dir("thinned"));
    let (whole, _) = write_recording(&cfg(&whole_dir), start.clone(), records.iter().cloned()).unwrap();
    let pool = RecorderPool::new(cfg(&thin_dir), 1).unwrap();
    let mut rec = pool.start(start);
    for r in &records {
        rec.send(r.clone());
    }
    let status = rec.status.clone();
    (rec.finish())();
    let dropped = status.lock().unwrap().dropped_states;
    assert!(dropped > 0, "the writer kept up with {states} states offered at once; nothing to fill");
    let thin =
        recordings(&thin_dir).into_iter().find(|p| p.extension().is_some_and(|e| e == "mcap")).expect("a recording");
    let thin_bytes = std::fs::read(&thin).unwrap();
    let read = Recording::read(&thin_bytes).unwrap();
    assert_eq!(read.gaps.iter().map(|g| g.states).sum::<u64>(), dropped, "{:?}", read.gaps);

    let (filled, f) = read.fill(&thin_bytes).unwrap();
    assert_eq!((f.gaps, f.states), (read.gaps.len(), dropped), "{f:?}");
    let dropped_events = status.lock().unwrap().dropped_events;
    assert!(dropped_events > 0, "no step event was skipped: {f:?}");
    assert_eq!(f.events, dropped_events);
    // Every message per state on every data channel, by its log time.
    let by_time = |bytes: &[u8]| {
        let mut m: BTreeMap<(String, u64), Vec<u8>> = BTreeMap::new();
        let mut scenes = 0;
        for msg in mcap::MessageStream::new(bytes).unwrap() {
            let msg = msg.unwrap();
            match msg.channel.topic.as_str() {
                "/scene" => scenes += 1,
                "/tf" | "/vehicles" | "/leader" | "/metrics" => {
                    assert!(
                        m.insert((msg.channel.topic.clone(), msg.log_time), msg.data.to_vec()).is_none(),
                        "two at one time"
                    );
                }
                _ => {}
            }
        }
        (m, scenes)
    };
    let (want, _) = by_time(&std::fs::read(&whole).unwrap());
    let (got, scenes) = by_time(&filled);
    let (thinned, _) = by_time(&thin_bytes);
    assert_eq!(want.len() as u64, 4 * states);
    assert_eq!(thinned.len() as u64, 4 * (states - dropped));
    let differ: Vec<_> = want.iter().filter(|(k, v)| got.get(*k) != Some(*v)).map(|(k, _)| k.clone()).take(5).collect();
    assert!(differ.is_empty(), "filled messages differ from the whole recording's: {differ:?}");
    assert_eq!(got.len(), want.len());
    assert_eq!(scenes, states, "one /scene message per state");
    // The original's messages are all there as they were, the gaps' events
    // too, and the step events skipped are back, as the whole one has them.
    let events = |bytes: &[u8]| -> Vec<(u64, Vec<u8>)> {
        mcap::MessageStream::new(bytes)
            .unwrap()
            .map(|m| m.unwrap())
            .filter(|m| m.channel.topic == "/events")
            .map(|m| (m.log_time, m.data.to_vec()))
            .collect()
    };
    let is_recorders = |d: &[u8]| serde_json::from_slice::<Value>(d).unwrap()["source"] == "recorder";
    let (thin_events, filled_events, whole_events) =
        (events(&thin_bytes), events(&filled), events(&std::fs::read(&whole).unwrap()));
    assert_eq!(filled_events.len() as u64, thin_events.len() as u64 + dropped_events);
    let mut ours: Vec<_> = filled_events.into_iter().filter(|(_, d)| !is_recorders(d)).collect();
    let mut theirs = whole_events;
    ours.sort();
    theirs.sort();
    assert_eq!(ours, theirs, "the filled file's events are the whole recording's, and the gap markers");
    // The filled file replays with every state compared.
    let again = Recording::read(&filled).unwrap().replay().unwrap();
    assert_eq!((again.states_compared as u64, again.first_mismatch), (states, None));

    // From the command line, read back by the PyPI reader.
    let out_file = thin_dir.join("filled.mcap");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_formation-server"))
        .arg("replay")
        .arg(&thin)
        .arg("--fill")
        .arg(&out_file)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(
        String::from_utf8_lossy(&out.stdout).contains(&format!("with {dropped} states and {dropped_events} events")),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    let py = python_summary(&out_file);
    assert_eq!(py["topics"]["/vehicles"]["count"].as_u64(), Some(states), "{py}");
    assert_eq!(py["in_order"], true);
    assert_eq!(py["chunks_without_message_indexes"], 0);
}
